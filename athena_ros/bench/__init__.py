"""Benchmarks behind ``athena-ros bench``: JSON results plus a section of RESULTS.md."""
