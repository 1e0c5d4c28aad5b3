"""tests/ros_required.py: an rclpy that cannot be imported is a failure once `make setup` ran
(its stamp exists) and a skip, saying why, where it never ran; checked with real pytest runs
on an interpreter whose rclpy is hidden."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("stamped", [True, False])
def test_hidden_rclpy_fails_after_setup_and_skips_before(tmp_path: Path, stamped: bool) -> None:
    hidden = tmp_path / "hidden" / "rclpy"
    hidden.mkdir(parents=True)
    (hidden / "__init__.py").write_text("raise ImportError('rclpy hidden by the test')\n")
    stamp = tmp_path / "venv" / ".stamps" / "athena_ros"
    if stamped:
        stamp.parent.mkdir(parents=True)
        stamp.touch()
    (tmp_path / "test_needs_ros.py").write_text(
        "from pathlib import Path\n"
        "from tests.ros_required import require\n\n"
        f"require('rclpy', stamp=Path({str(stamp)!r}))\n\n"
        "def test_uses_ros():\n    pass\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(hidden.parent), str(REPO)])}
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
         "--rootdir", str(tmp_path), str(tmp_path / "test_needs_ros.py")],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )
    if stamped:
        assert proc.returncode != 0, proc.stdout
        assert "cannot import rclpy" in proc.stdout and "rerun `make setup`" in proc.stdout
        assert "skipped" not in proc.stdout
    else:
        assert proc.returncode == 5, proc.stdout  # the module skipped: nothing collected
        assert "1 skipped" in proc.stdout and "installed by `make setup`" in proc.stdout


def test_this_venv_is_set_up_and_imports_rclpy() -> None:
    """Where `make setup` ran, the ROS tests run: rclpy and our messages import."""
    from tests.ros_required import require, setup_stamp

    if not setup_stamp().exists():
        pytest.skip(f"not a `make setup` venv ({setup_stamp()} missing)")
    require("rclpy")
    require("athena_msgs.msg")
