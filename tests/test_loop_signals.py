"""Processes: `athena-ros loop` stopped by SIGTERM or SIGHUP (`timeout`, systemd,
CI) stops every node it started, as SIGINT does; killed outright (SIGKILL), its nodes exit by
themselves (Linux parent-death signal)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")

from tests.nodes_harness import NodeProcess  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
NODES = ("sim_robot", "recorder", "labeler")


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of ``pid``, None if there is no such process."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return fields[0], int(fields[1])


def alive(pid: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat[0] not in ("Z", "X")  # a zombie has exited


def node_children(parent: int) -> dict[str, int]:
    """The athena_ros node processes whose parent is ``parent``: name -> pid."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        stat = _stat(int(entry.name))
        if stat is None or stat[1] != parent:
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in cmdline]
        for name in NODES:  # lib/athena_ros/NAME runs `python -m athena_ros.nodes.NAME`
            if f"athena_ros.nodes.{name}" in args or any(
                    a.endswith(f"lib/athena_ros/{name}") for a in args):
                found[name] = int(entry.name)
    return found


def start_loop(tmp_path: Path) -> subprocess.Popen:
    code = "import sys; from athena_ros.cli import main; sys.exit(main(sys.argv[1:]))"
    args = ["loop", "--bags", str(tmp_path / "bags"), "--dataset", "signals", "--tasks",
            "lift_right", "--demos", "1", "--rollouts", "1", "--preset", "tiny",
            "--train-steps", "5", "--finetune-steps", "5"]
    return subprocess.Popen([sys.executable, "-c", code, *args], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_for_nodes(loop: subprocess.Popen, timeout: float = 120.0) -> dict[str, int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        children = node_children(loop.pid)
        if len(children) == len(NODES):
            time.sleep(3.0)  # let them get on the graph, so they are truly running
            return children
        assert loop.poll() is None, loop.communicate()[0]
        time.sleep(0.2)
    loop.kill()
    raise AssertionError(f"the loop did not start {NODES}: {loop.communicate()[0]}")


def _cleanup(pids: dict[str, int]) -> None:
    for pid in pids.values():
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_stop_signal_stops_every_node_the_loop_started(tmp_path: Path, sig: int) -> None:
    loop = start_loop(tmp_path)
    children = wait_for_nodes(loop)
    try:
        loop.send_signal(sig)
        out, _ = loop.communicate(timeout=90)
        survivors = {n: p for n, p in children.items() if alive(p)}
        assert not survivors, f"nodes left running after {sig.name}: {survivors}\n{out}"
        assert loop.returncode == 130, out
        assert f"interrupted ({sig.name})" in out and "Traceback" not in out, out
    finally:
        if loop.poll() is None:
            loop.kill()
        _cleanup(children)


def test_nodes_exit_when_the_loop_is_killed(tmp_path: Path) -> None:
    loop = start_loop(tmp_path)
    children = wait_for_nodes(loop)
    try:
        loop.kill()  # SIGKILL: no handler of the loop runs
        loop.wait(timeout=30)
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and any(alive(p) for p in children.values()):
            time.sleep(0.2)
        survivors = {n: p for n, p in children.items() if alive(p)}
        assert not survivors, f"nodes outlived the killed loop: {survivors}"
    finally:
        _cleanup(children)


READY = {"sim_robot": "simulating", "recorder": "recording", "labeler": "labeling"}


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
@pytest.mark.parametrize("name", NODES)
def test_a_node_stops_on_a_signal_alone_on_the_graph(tmp_path: Path, name: str, sig: int) -> None:
    """SIGTERM (the parent-death signal) or SIGINT stops a node soon after it started, with
    nobody else on the graph, and it exits 0: no hang in rcl_wait, no abort at exit (the
    recorder's topic thread once outlived its node: "terminate called without an active
    exception"). Three tries each, at different points of the spin: both failures came only
    some of the time."""
    for attempt in range(3):
        node = NodeProcess(name, tmp_path, {"bag_root": str(tmp_path / "bags")}, cwd=tmp_path)
        try:
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline and READY[name] not in node.output():
                assert node.alive(), node.output()
                time.sleep(0.2)
            time.sleep(0.5 * attempt)  # signal it at different points of its spin
            node.proc.send_signal(sig)
            try:
                code = node.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                raise AssertionError(f"{name} outlived {sig.name} (try {attempt}):\n"
                                     f"{node.output()}") from None
            assert code == 0, node.output()
            assert "Traceback" not in node.output(), node.output()
        finally:
            node.kill()
