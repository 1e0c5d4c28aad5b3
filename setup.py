"""Shim for colcon's ament_python build (`setup.py install`); metadata is in pyproject.toml.

``python_requires`` is given here as a plain string rather than as ``requires-python`` in
pyproject.toml: colcon-python-setup-py 0.2.9 reads setup metadata through ``repr`` and cannot
parse the ``SpecifierSet`` that setuptools makes of the pyproject field.
"""

from setuptools import setup

setup(python_requires=">=3.11")
