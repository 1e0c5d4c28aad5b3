"""Policies of the test suite that plug into athena_ros from outside (``--adapter``)."""
