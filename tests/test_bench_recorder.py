"""``athena-ros bench recorder`` itself: a run that does not fit the disk is refused before
anything starts; a short run counts every message from the bag and deletes the bag after."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")


def _bench(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "athena_ros.cli", "bench", "recorder", "--qos", "reliable",
         "--beside-curation", "no", "--no-ceilings", "--results", "", "--out",
         str(tmp_path / "result.json"), "--work", str(tmp_path / "work"), *args],
        capture_output=True, text=True, timeout=180)


def test_a_run_too_large_for_the_disk_is_refused_before_it_starts(tmp_path):
    # 10^7 s at 30 Hz is about 1.2 PB: no disk here has that
    done = _bench(tmp_path, "--seconds", "1e7", "--rates", "30")
    assert done.returncode == 2, done.stdout + done.stderr
    assert "GB are free" in done.stdout and "shorten --seconds" in done.stdout
    assert not (tmp_path / "work" / "logs").exists()  # no recorder was started
    assert not (tmp_path / "result.json").exists()


@pytest.mark.ros
@pytest.mark.slow
def test_a_short_run_counts_from_the_bag_and_deletes_it(tmp_path):
    done = _bench(tmp_path, "--seconds", "3", "--rates", "10")
    assert done.returncode == 0, done.stdout + done.stderr
    (run,) = json.loads((tmp_path / "result.json").read_text())["runs"]
    for topic, counts in run["topics"].items():
        assert counts["published"] >= (25 if topic.startswith("/cam") else 140), topic
        assert counts["recorded"] == counts["published"] and counts["lost"] == 0, topic
    assert run["MB_per_s"] > 30  # 4 x 921,600-byte frames at 10 Hz: 36.9 MB/s
    bags = tmp_path / "work" / "bags"
    assert bags.is_dir() and not any(bags.rglob("*.mcap"))  # read, then deleted


@pytest.mark.ros
@pytest.mark.slow
def test_stock_publishers_get_the_bags_count_beside_the_truth_for_every_topic(tmp_path):
    # The publisher stops with the demo (0.3 s after the request), on the stock DDS settings.
    done = _bench(tmp_path, "--seconds", "5", "--rates", "30", "--publishers", "stock",
                  "--publisher-stops", "--results", str(tmp_path / "RESULTS.md"))
    assert done.returncode == 0, done.stdout + done.stderr
    (run,) = json.loads((tmp_path / "result.json").read_text())["runs"]
    assert run["publisher_stops"] and len(run["topics"]) == 7
    for topic, counts in run["topics"].items():
        assert counts["recorder_method"] in ("exact", "stamps"), topic
        assert counts["recorder_reported_lost"] == counts["lost_in_span"], (topic, counts)
    table = (tmp_path / "RESULTS.md").read_text()
    assert "the bag's count" in table and "counted by" in table and "**no**" not in table
