"""Test-session environment: a localhost-only DDS graph on a domain of its own.

Set before anything imports rclpy (README "Stack notes": DDS discovery multicasts on the
network by default): ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST keeps discovery on loopback,
ROS_DOMAIN_ID is unique per test session (derived from the pid, so two sessions on one machine
do not see each other), ROS_LOG_DIR lives in the build tree, and the venv is the ament prefix.
Shared fixture: ``tmpfs``, a 1 MiB disk for the full-disk tests.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
VENV = Path(sys.prefix)

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)
os.environ["ROS_LOG_DIR"] = str(REPO / "build" / "ros_log")
os.environ.setdefault("AMENT_PREFIX_PATH", str(VENV))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")
Path(os.environ["ROS_LOG_DIR"]).mkdir(parents=True, exist_ok=True)


@pytest.fixture()
def tmpfs(tmp_path: Path):
    """A 1 MiB tmpfs: a disk that fills up."""
    small = tmp_path / "small"
    small.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(small)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs (needs root and mount rights): {proc.stderr.strip()}")
    try:
        yield small
    finally:
        subprocess.run(["umount", "-l", str(small)], check=False)
