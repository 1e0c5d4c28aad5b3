"""Training and scoring nodes run below the recorder (nice, bounded torch threads), and every
node uses the shipped shared-memory DDS profile unless told otherwise."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")

from athena_ros.nodes.autogroup import session_nice  # noqa: E402
from athena_ros.nodes.common import DDS_PROFILE_ENV, default_threads, use_dds_profile  # noqa: E402
from tests.nodes_harness import NodeProcess  # noqa: E402


def test_nodes_default_to_the_shared_memory_profile(monkeypatch) -> None:
    monkeypatch.delenv(DDS_PROFILE_ENV, raising=False)
    monkeypatch.delenv("ATHENA_DDS_PROFILE", raising=False)
    path = use_dds_profile()
    assert path and os.environ[DDS_PROFILE_ENV] == path
    text = Path(path).read_text()
    assert "<type>SHM</type>" in text and "<segment_size>67108864</segment_size>" in text
    monkeypatch.setenv(DDS_PROFILE_ENV, "/elsewhere.xml")
    assert use_dds_profile() == "/elsewhere.xml"  # a profile already chosen is kept
    monkeypatch.delenv(DDS_PROFILE_ENV)
    monkeypatch.setenv("ATHENA_DDS_PROFILE", "off")
    assert use_dds_profile() is None and DDS_PROFILE_ENV not in os.environ


def _nice_of_threads(pid: int) -> set[int]:
    values = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/stat") as f:
            values.add(int(f.read().rsplit(")", 1)[1].split()[16]))
    return values


@pytest.mark.ros
@pytest.mark.slow
def test_finetuner_runs_niced_with_bounded_threads(tmp_path: Path) -> None:
    node = NodeProcess("finetuner", tmp_path, {"bag_root": str(tmp_path)})
    try:
        deadline = time.monotonic() + 60
        line = f"{default_threads()} torch thread(s), nice 10"
        while line not in node.output():
            assert node.alive() and time.monotonic() < deadline, node.output()[-3000:]
            time.sleep(0.2)
        assert _nice_of_threads(node.proc.pid) == {10}  # every thread, DDS ones included
        if session_nice() is not None:  # alone in its session: the session is niced too
            with open(f"/proc/{node.proc.pid}/autogroup") as f:
                assert f.read().split()[-1] == "10"
    finally:
        node.stop()
    assert default_threads() == max(1, (len(os.sched_getaffinity(0)) - 1) // 2)
