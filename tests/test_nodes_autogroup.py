"""A niced node alone in its session lowers its session's autogroup too (niceness alone ranks
threads only within a session), and leaves a session it shares with others alone."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from athena_ros.nodes.autogroup import session_nice

PROBE = """
import json, subprocess, sys
from athena_ros.nodes.autogroup import lower_session_priority, session_nice, session_strangers
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
try:
    print(json.dumps({"strangers": session_strangers(), "done": lower_session_priority(10),
                      "nice": session_nice()}))
finally:
    child.kill()
"""


def _probe(sibling: bool) -> dict:
    """Run the probe as the leader of a fresh session; with ``sibling`` it first starts a
    process that shares the session but is neither its child nor its parent (a launch
    file's other node): a shell leads the session and starts both."""
    code = PROBE
    if sibling:  # the shell leads the session: its other child is the probe's sibling
        script = f"sleep 30 >/dev/null & {sys.executable} -c \"$0\"; kill $!"
        out = subprocess.run(["sh", "-c", script, code], capture_output=True, text=True,
                             timeout=60, start_new_session=True).stdout
    else:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             timeout=60, start_new_session=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_a_session_of_its_own_gets_the_nodes_nice() -> None:
    if session_nice() is None:
        pytest.skip("this kernel has no scheduler autogroups (niceness ranks threads "
                    "machine-wide)")
    alone = _probe(sibling=False)
    assert alone["strangers"] == [], alone  # its own child does not count
    assert alone["done"] == "session nice 10" and alone["nice"] == 10, alone


def test_a_shared_session_keeps_its_nice() -> None:
    if session_nice() is None:
        pytest.skip("this kernel has no scheduler autogroups (niceness ranks threads "
                    "machine-wide)")
    shared = _probe(sibling=True)
    assert len(shared["strangers"]) == 1, shared  # the shell's other child, `sleep 30`
    assert "its nice stays" in shared["done"] and shared["nice"] == 0, shared
