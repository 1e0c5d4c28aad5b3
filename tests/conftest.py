"""Test-session environment: a localhost-only DDS graph on a domain of its own.

Set before anything imports rclpy (README "Stack notes": DDS discovery multicasts on the
network by default): ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST keeps discovery on loopback,
ROS_DOMAIN_ID is unique per test session (a domain no other session on this machine holds, so
two sessions do not see each other), ROS_LOG_DIR lives in the build tree, and the venv is the
ament prefix.
Shared fixtures: ``sim_dataset`` (the plugin tests/sim_fixtures.py), ``tmpfs_factory`` (a
tmpfs of a given size, unmounted after the test) and ``tmpfs``, a 1 MiB disk for the full-disk
tests; before every test the Fast DDS segments that killed nodes left in /dev/shm (mapped or
held by no process) are removed.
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

#: Fixtures shared between modules (a plugin each, not recipes copied between tests).
pytest_plugins = ["tests.sim_fixtures"]


def _claim_domain() -> int:
    """A ROS domain (1-101, never the default 0 a robot's graph runs on) that no other test
    session on this machine holds: each session keeps an flock on its domain's file for its
    lifetime (the kernel frees it when the session dies); the pid only picks where to start."""
    import fcntl

    locks = Path(os.environ.get("TMPDIR", "/tmp")) / "athena_ros_test_domains"
    locks.mkdir(exist_ok=True)
    start = os.getpid() % 101
    for k in range(101):
        domain = 1 + (start + k) % 101
        fh = open(locks / f"{domain}.lock", "w")  # noqa: SIM115 (held for the session)
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        _DOMAIN_LOCK.append(fh)
        return domain
    return 1 + start  # every domain held: share one, as before


_DOMAIN_LOCK: list = []
os.environ["ROS_DOMAIN_ID"] = str(_claim_domain())
os.environ["ROS_LOG_DIR"] = str(REPO / "build" / "ros_log")
os.environ.setdefault("AMENT_PREFIX_PATH", str(VENV))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")
Path(os.environ["ROS_LOG_DIR"]).mkdir(parents=True, exist_ok=True)


@pytest.fixture()
def tmpfs_factory(tmp_path: Path):
    """``make(name, size)``: a tmpfs of ``size`` (mount's ``size=``, e.g. ``1m``) mounted at
    ``tmp_path / name``, unmounted after the test; the test skips where it cannot mount."""
    mounted: list[Path] = []

    def make(name: str, size: str) -> Path:
        path = tmp_path / name
        path.mkdir()
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.skip("cannot mount a tmpfs (needs root and mount rights): "
                        f"{proc.stderr.strip()}")
        mounted.append(path)
        return path

    try:
        yield make
    finally:
        for path in mounted:
            subprocess.run(["umount", "-l", str(path)], check=False)


@pytest.fixture()
def tmpfs(tmpfs_factory):
    """A 1 MiB tmpfs: a disk that fills up."""
    return tmpfs_factory("small", "1m")


def stale_dds_segments() -> list[Path]:
    """Fast DDS shared-memory files in /dev/shm that no live process maps or holds open:
    what a killed node left behind (README "Stack notes")."""
    shm = Path("/dev/shm")
    files = [p for p in shm.glob("*fastrtps_*")] if shm.is_dir() else []
    if not files:
        return []
    used: set[str] = set()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            used.update(line.split(None, 5)[5].strip() for line in
                        (proc / "maps").read_text().splitlines() if "/dev/shm/" in line)
            used.update(os.readlink(fd) for fd in (proc / "fd").iterdir())
        except (OSError, IndexError):  # a process that ended meanwhile, or not ours to read
            continue
    return [p for p in files if str(p) not in used]


@pytest.fixture(autouse=True)
def _no_stale_dds_segments():
    """Before each test, remove the segments killed nodes left: piled up over the suite they
    slowed nodes' start and shutdown until a node outlived its killed parent."""
    for path in stale_dds_segments():
        path.unlink(missing_ok=True)
    yield
