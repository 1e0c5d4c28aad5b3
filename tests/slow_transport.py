"""A slowed or frozen transport between a publisher and the recorder, made to order.

The relay (tests/delay_relay.cpp, built here once per source with the Fast DDS of the venv) is
its own process, started as a driver would be: it takes each message of a topic that the
publisher publishes under a private name (``/slow<topic>``) and republishes it on the real
topic ``delay_s`` after its publication, bytes and DDS source timestamp unchanged, so the
recorder sees a transport that is ``delay_s`` late. SIGSTOP freezes it (what comes in waits in
its shared-memory port), SIGCONT lets the backlog out.
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
from pathlib import Path

SOURCE = Path(__file__).with_name("delay_relay.cpp")
PRIVATE = "/slow"
#: The DDS type names rmw_fastrtps gives the ROS types the relay carries.
DDS_TYPES = {"sensor_msgs/msg/JointState": "sensor_msgs::msg::dds_::JointState_",
             "sensor_msgs/msg/Image": "sensor_msgs::msg::dds_::Image_"}


def private(topic: str) -> str:
    """The name the publisher gives ``topic`` for the relay to carry it."""
    return PRIVATE + topic


def remaps(topics) -> list[str]:
    """The load generator's arguments that publish ``topics`` under their private names."""
    return [a for t in topics for a in ("--remap", f"{t}:={private(t)}")]


def relay_binary() -> Path:
    """The relay's executable, compiled (about 10 s) once per source and venv."""
    prefix = Path(sys.prefix)
    libs = Path(sysconfig.get_paths()["purelib"]) / "ros_fastrtps.libs"
    fastdds = (prefix / "lib" / "libfastrtps.so").stat()  # a reinstalled Fast DDS: rebuild
    key = hashlib.sha256(SOURCE.read_bytes() + f"{prefix}:{fastdds.st_size}:"
                         f"{fastdds.st_mtime_ns}".encode()).hexdigest()[:16]
    binary = Path(tempfile.gettempdir()) / f"athena_delay_relay-{key}"
    if binary.exists():
        return binary
    tmp = binary.with_suffix(f".{os.getpid()}.tmp")
    cmd = ["g++", "-std=c++17", "-O1", "-o", str(tmp), str(SOURCE), f"-I{prefix}/include",
           f"-L{prefix}/lib", "-lfastrtps", "-lfastcdr", "-pthread",
           f"-Wl,--disable-new-dtags,-rpath,{prefix}/lib:{libs}", f"-Wl,-rpath-link,{libs}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"building the delay relay failed:\n{done.stderr[-3000:]}"
    tmp.replace(binary)  # atomic: a concurrent build finds a whole file or none
    return binary


class DelayRelay:
    """The relay process carrying ``topics`` (name -> ROS type) ``delay_s`` late."""

    def __init__(self, topics: dict[str, str], delay_s: float, log_path: Path) -> None:
        args = [str(relay_binary()), f"{delay_s:g}"]
        for topic, type_name in topics.items():
            args += ["rt" + private(topic), "rt" + topic, DDS_TYPES[type_name]]
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=self._log, text=True,
                                     env=dict(os.environ), start_new_session=True)
        self.frozen_s = 0.0
        self._frozen_at: float | None = None

    def wait_ready(self) -> None:
        """Until every output topic has a reader (the recorder's subscription)."""
        line = self.proc.stdout.readline().strip()
        assert line == "relaying", f"delay relay did not start: {line!r}\n" + (
            self.log_path.read_text()[-2000:])
        # the middleware's log lines on its stdout from now on: drained, never a full pipe
        threading.Thread(target=self.proc.stdout.read, daemon=True).start()

    def freeze(self) -> None:
        if self._frozen_at is None:
            os.kill(self.proc.pid, signal.SIGSTOP)
            self._frozen_at = time.monotonic()

    def thaw(self) -> None:
        if self._frozen_at is not None:
            os.kill(self.proc.pid, signal.SIGCONT)
            self.frozen_s += time.monotonic() - self._frozen_at
            self._frozen_at = None

    def kill(self) -> None:
        """SIGKILL: what it holds dies with it, as with a transport that fails."""
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)
        self._frozen_at = None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.thaw()
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._log.close()


class Freezes:
    """Freezes of ``relay`` at given seconds (``[(from, to), ...]``) after ``begin()``, and its
    death at ``kill_at`` seconds (None: none); :meth:`tick` from the test's spin loop applies
    them."""

    def __init__(self, relay: DelayRelay | None, spans: list[tuple[float, float]],
                 kill_at: float | None = None) -> None:
        self.relay, self.spans, self.kill_at, self.t0 = relay, list(spans), kill_at, None

    def begin(self) -> None:
        self.t0 = time.monotonic()

    def tick(self) -> None:
        if self.relay is None or self.t0 is None:
            return
        now = time.monotonic() - self.t0
        if self.kill_at is not None and now >= self.kill_at:
            self.relay.kill()
        elif any(a <= now < b for a, b in self.spans):
            self.relay.freeze()
        else:
            self.relay.thaw()

    def finish(self) -> None:
        """Let the freezes still to come or under way run their course, then thaw."""
        if self.relay is None or self.t0 is None:
            return
        end = self.t0 + max([b for _, b in self.spans] + [self.kill_at or 0.0])
        while time.monotonic() < end:
            self.tick()
            time.sleep(0.01)
        self.relay.thaw()
