"""`athena-ros doctor` on a live graph: a load generator on the stock DDS settings (2 cameras of
480x640 rgb8, larger than the stock shared-memory segment) gets its publishers' QoS listed, its
rates measured, its late control topics found and the fix named; the same publisher with the
fix is fine; a camera whose writer drops frames itself has its drops per second counted from
the header stamps."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from tests.ros_required import require

require("rclpy")

from athena_ros.bench.loadgen import CAMERAS, CONTROL, publisher_env  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _doctor(tmp_path, publishers: str, cameras: int, *loadgen: str
            ) -> subprocess.CompletedProcess:
    env = publisher_env(dict(os.environ), publishers)
    gen = subprocess.Popen(
        [sys.executable, "-m", "athena_ros.bench.loadgen", "--rate", "30", "--cameras",
         str(cameras), "--seconds", "12", "--out", str(tmp_path / "published.json"), *loadgen],
        stdout=subprocess.DEVNULL, env=env)
    try:
        topics = ",".join([*CONTROL, *CAMERAS[:cameras]])
        return subprocess.run(
            [sys.executable, "-m", "athena_ros.cli", "doctor", "--topics", topics,
             "--seconds", "4"], capture_output=True, text=True, timeout=120)
    finally:
        gen.kill()
        gen.wait(timeout=30)


def test_doctor_finds_late_control_topics_behind_stock_camera_publishers(tmp_path):
    done = _doctor(tmp_path, "stock", 2)
    out = done.stdout
    assert done.returncode == 1, out + done.stderr
    assert "published by athena_loadgen (reliable, volatile)" in out
    assert "/cam_high [sensor_msgs/msg/Image]" in out and "900 KiB" in out
    assert "PROBLEM: latency p99" in out or "lost" in out, out
    assert "FIX: in the launch of athena_loadgen set FASTRTPS_DEFAULT_PROFILES_FILE" in out
    assert "fastdds_drivers.xml" in out


def test_doctor_passes_a_driver_with_the_fix(tmp_path):
    done = _doctor(tmp_path, "drivers", 0)  # control topics only: no load to be late behind
    assert done.returncode == 0, done.stdout + done.stderr
    assert "3 of 3 topics fine" in done.stdout
    rate = re.search(r"/action \[sensor_msgs/msg/JointState\] ([\d.]+) Hz", done.stdout)
    assert rate and 40 <= float(rate.group(1)) <= 60, done.stdout  # the generator's 50 Hz


def test_doctor_counts_the_frames_a_publisher_drops_itself(tmp_path):
    # The drivers' step (the transport loses nothing); the writer drops a fifth of the frames
    # before its middleware numbers them: no sequence gap, only the stamps show them.
    done = _doctor(tmp_path, "drivers", 1, "--height", "120", "--width", "160",
                   "--drop-frames", "0.2")
    out = done.stdout
    assert done.returncode == 1, out + done.stderr
    rate = re.search(r"/cam_high .*\n(?:    .*\n)*?    dropped by its publisher: ([\d.]+) "
                     r"frames/s", out)
    assert rate and 3.0 <= float(rate.group(1)) <= 9.0, out  # 30 Hz x 0.2
    assert "athena_loadgen dropped" in out and "no sequence gap shows them" in out
    control = re.search(r"/action .*\n(?:    .*\n)*?    dropped by its publisher: ([\d.]+)", out)
    assert control and float(control.group(1)) == 0.0, out
