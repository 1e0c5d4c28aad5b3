"""Niceness that holds across sessions: Linux's scheduler autogroups.

With ``kernel.sched_autogroup_enabled=1`` (the default of most desktop and many server
kernels) the CPU is shared between *sessions* first, and a thread's niceness only ranks it
against the threads of its own session. A node started in its own session (``athena-ros
loop`` and ``bench recorder`` start every node so; so does a second terminal) at nice 10 then
takes as much CPU as the recorder's session, and so does every other session on the machine:
the recorder, which needs about a third of a core at an ALOHA's load, falls behind once its
share drops below that, its Fast DDS shared-memory port overflows, and the lost messages are
repaired only at the publishers' next heartbeat (seconds). The session's own nice,
``/proc/self/autogroup``, is what ranks it: :func:`lower_session_priority` raises it to the
node's nice when nothing else shares the session (raising it needs no privilege).
"""

from __future__ import annotations

import os
import time

AUTOGROUP = "/proc/self/autogroup"
ENABLED = "/proc/sys/kernel/sched_autogroup_enabled"


def _stat(pid: str) -> tuple[int, int] | None:
    """(parent pid, session id) of ``pid``, None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return int(fields[1]), int(fields[3])


def session_strangers(pid: int | None = None) -> list[int]:
    """Processes in the session of ``pid`` (default: this one) that are neither its ancestors
    nor its descendants: the ones a session-wide nice would lower as well."""
    me = os.getpid() if pid is None else pid
    sid = os.getsid(me)
    parents = {}
    for p in filter(str.isdigit, os.listdir("/proc")):
        st = _stat(p)
        if st is not None:
            parents[int(p)] = st
    ancestors, p = set(), me
    while p in parents and p not in ancestors:
        ancestors.add(p)
        p = parents[p][0]

    def descends(q: int) -> bool:
        seen = set()
        while q in parents and q not in seen:
            if q == me:
                return True
            seen.add(q)
            q = parents[q][0]
        return False

    return sorted(q for q, (_, s) in parents.items()
                  if s == sid and q not in ancestors and not descends(q))


def session_nice() -> int | None:
    """This session's autogroup nice, None where the kernel has no autogroups (or they are
    off: then niceness already ranks threads machine-wide)."""
    try:
        with open(ENABLED) as f:
            if f.read().strip() != "1":
                return None
        with open(AUTOGROUP) as f:
            return int(f.read().split()[-1])  # "/autogroup-123 nice 0"
    except (OSError, ValueError, IndexError):
        return None


def lower_session_priority(nice: int) -> str:
    """Raise this session's autogroup nice to ``nice`` when the session holds only this
    process, its ancestors and its children; returns what was done (for the node's log)."""
    current = session_nice()
    if nice <= 0 or current is None or current >= nice:
        return "session nice unchanged"
    strangers = session_strangers()
    if strangers:  # e.g. one launch file's nodes: their nices already rank them
        return f"session shared with {len(strangers)} other process(es): its nice stays"
    for attempt in range(3):  # the kernel refuses more than 10 changes a second (EAGAIN)
        try:
            with open(AUTOGROUP, "w") as f:
                f.write(str(nice))
            return f"session nice {nice}"
        except BlockingIOError:
            time.sleep(0.11 * (attempt + 1))
        except OSError as exc:
            return f"cannot set the session's nice: {exc}"
    return "cannot set the session's nice: the kernel kept refusing (EAGAIN)"
