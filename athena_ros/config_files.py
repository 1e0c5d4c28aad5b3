"""Where the shipped configuration files are: ``config/<name>`` of the source tree, else the
installed ``<prefix>/share/athena_ros/config/<name>``. A leaf: imports nothing of the project."""

from __future__ import annotations

import os
import sys


def config_path(name: str) -> str:
    """The path of the shipped config file ``name`` (e.g. ``influence.yaml``); raises
    FileNotFoundError naming the places searched."""
    here = os.path.dirname(os.path.abspath(__file__))
    candidates = [
        os.path.join(here, "..", "config", name),
        os.path.join(sys.prefix, "share", "athena_ros", "config", name),
    ]
    for path in candidates:
        if os.path.isfile(path):
            return os.path.normpath(path)
    raise FileNotFoundError(f"{name} not found in {candidates}")
