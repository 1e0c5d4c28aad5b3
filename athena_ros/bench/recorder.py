"""``athena-ros bench recorder``: does the recorder keep an ALOHA's full sensor load?

For each camera rate x camera QoS x (with / without a curate + fine-tune job beside it,
:mod:`athena_ros.bench.beside`): start
the recorder node as ``ros2 run`` would (default parameters, the shipped DDS profile), a load
generator in its own process (:mod:`athena_ros.bench.loadgen`: 4 x 480x640 rgb8 cameras,
both joint states and ``/action`` at 50 Hz, pre-serialized, sequence-numbered, with the DDS
settings of ``--publishers``: stock, our profile, LARGE_DATA or a profile file), record one
episode of ``--seconds`` and stop it while the load keeps coming (with ``--publisher-stops``:
while the publisher stops with it, 0.3 s after the request, as a teleop leader does when the
operator ends the demo). Ground truth comes from the
bag itself (read with the mcap library, :mod:`athena_ros.bench.recorder_topics`): a message
published at least 20 ms before the stop request that is not in the bag is lost; latency is
header stamp (publication) to reception. Reports per topic published/recorded/lost, latency
percentiles, what the recorder itself reported (``athena.lost.<topic>``,
``athena.latency_ms.<topic>``), MB/s kept, the recorder's CPU, the stop latency, and in the
same run the ceilings: the mcap writer in-process and the disk
(:mod:`athena_ros.bench.recorder_ceilings`).
Each run's bag is deleted once read; a run that would not fit on the disk is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TextIO

from . import beside as beside_job
from . import common
from .recorder_ceilings import measure_ceilings
from .recorder_topics import read_bag, render, topic_truth

HEADING = "Recorder capacity (`athena-ros bench recorder`)"
#: Runs whose publishers are not on our profile (a real robot's drivers).
HEADING_PUBLISHERS = "Recorder with stock publishers"
CAMERAS = ("/cam_high", "/cam_low", "/cam_left_wrist", "/cam_right_wrist")
CONTROL = ("/follower_left/joint_states", "/follower_right/joint_states", "/action")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser, "recorder")
    parser.add_argument("--seconds", type=float, default=300.0, help="episode length per run")
    parser.add_argument("--rates", default="10,30,50", help="camera rates (Hz), comma-separated")
    parser.add_argument("--qos", default="reliable,sensor_data", help="camera QoS presets")
    parser.add_argument("--beside-curation", choices=("no", "yes", "both"), default="both",
                        help="run a curate + fine-tune loop (athena-ros curate, then train on "
                        "the kept demos; 1 torch thread, niced) beside the recorder")
    parser.add_argument("--beside-nice", type=int, default=10,
                        help="niceness of the job beside (10: the curator/finetuner default)")
    parser.add_argument("--beside-sched", choices=("other", "batch", "idle"), default="other",
                        help="Linux scheduling policy of the job beside")
    parser.add_argument("--work", default="build/bench/recorder_work",
                        help="bags and logs (each bag is deleted once read)")
    parser.add_argument("--no-ceilings", action="store_true", help="skip writer/disk ceilings")
    parser.add_argument("--stall-recorder", default="",
                        help="EVERY,SECONDS: freeze the recorder's process (SIGSTOP) for SECONDS "
                        "every EVERY seconds of the episode (a recorder without CPU, on purpose)")
    parser.add_argument("--keep-bags", action="store_true",
                        help="keep each run's bag under --work/bags (to study it)")
    parser.add_argument("--recorder-nice", type=int, default=0,
                        help="the recorder's nice parameter (default 0: as `ros2 run` starts it)")
    parser.add_argument("--publishers", default="profile",
                        help="the load generator's DDS settings, comma-separated runs: stock "
                        "(Jazzy's defaults, as a driver's launch leaves them), profile "
                        "(config/fastdds_shm.xml), large_data (FASTDDS_BUILTIN_TRANSPORTS="
                        "LARGE_DATA) or a Fast DDS profile XML file")
    parser.add_argument("--publisher-stops", action="store_true",
                        help="the load generator stops 0.3 s after the stop request (a teleop "
                        "leader ending with the demo) instead of publishing 3 s past it")
    parser.add_argument("--recorder-dds", default="profile",
                        help="the recorder's DDS settings, as --publishers (default: profile, "
                        "what the node loads by itself)")


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _recorder_params(bags: Path, dataset: str, qos: str, nice: int = 0) -> list[str]:
    from athena_ros.nodes.common import param_args

    topics = [*CONTROL, *CAMERAS]
    types = ["sensor_msgs/msg/JointState"] * 3 + ["sensor_msgs/msg/Image"] * 4
    return param_args({"bag_root": str(bags), "dataset": dataset, "topics": topics,
                       "types": types, "qos": ["reliable"] * 3 + [qos] * 4, "nice": nice})


def _bytes_per_run(rate: float, seconds: float) -> int:
    """What one run writes: 4 rgb8 480x640 cameras at ``rate`` and 3 x 50 Hz joint states over
    the episode, 10 s more for the stop wait, 5% for MCAP's records and indexes."""
    per_s = 4 * rate * (480 * 640 * 3 + 200) + 3 * 50 * 600
    return int(1.05 * per_s * (seconds + 10.0))


def check_free_space(path: Path, need: int, what: str) -> None:
    """Refuse (RuntimeError) when ``need`` bytes plus the recorder's 1 GB floor (min_free_mb)
    and 1 GB of slack are not free under ``path``."""
    free = shutil.disk_usage(path).free
    if free < need + 2_000_000_000:
        raise RuntimeError(
            f"{what} writes about {need / 1e9:.1f} GB, but only {free / 1e9:.1f} GB are free "
            f"under {path} (plus 2 GB kept free); free space, choose a --work on a larger disk "
            "or shorten --seconds")


def _threads_of_group(pgid: int) -> dict[str, list[int]]:
    """Niceness and scheduling policy of every thread of every process in group ``pgid``."""
    nices, policies = set(), set()
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            tids = os.listdir(f"/proc/{pid}/task")
            for tid in tids:
                with open(f"/proc/{pid}/task/{tid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                if int(fields[2]) == pgid:
                    nices.add(int(fields[16]))
                    policies.add(int(fields[38]))
        except (OSError, IndexError):
            continue  # gone meanwhile
    return {"nice": sorted(nices), "policy": sorted(policies)}


def _await_recount(path: Path, recorder: subprocess.Popen, quiet_s: float = 3.0,
                   limit_s: float = 30.0) -> None:
    """Wait until the recorder stopped correcting the bag's losses (messages of the episode
    that arrive after the save are added by its 1 Hz timer): custom_data unchanged for
    ``quiet_s``, at most ``limit_s``."""
    from athena_ros.episodes.labels import read_metadata

    last, since, end = None, time.monotonic(), time.monotonic() + limit_s
    while time.monotonic() < end and recorder.poll() is None:
        custom = read_metadata(path).get("custom_data")
        if custom != last:
            last, since = custom, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return
        time.sleep(0.5)


def _stall(pid: int, every_s: float, for_s: float, done: threading.Event) -> None:
    """Freeze process ``pid`` for ``for_s`` every ``every_s`` until ``done``."""
    while not done.wait(every_s):
        os.kill(pid, signal.SIGSTOP)
        try:
            done.wait(for_s)
        finally:
            os.kill(pid, signal.SIGCONT)


def _call(node, executor, srv_type, name: str, request, timeout: float = 30.0):
    from athena_ros.nodes.common import call_service

    client = node.create_client(srv_type, name)
    try:
        return call_service(client, request, timeout_s=timeout, wait_s=timeout,
                            spin=lambda s: executor.spin_once(timeout_sec=s))
    finally:
        node.destroy_client(client)


def _start_recorder(log: Path, params: list[str], env: dict) -> tuple[subprocess.Popen, TextIO]:
    """The installed recorder node with ``params``, as ``ros2 run`` starts it, in a session of
    its own, its output into ``log``: the process and the open log."""
    from ament_index_python.packages import get_package_prefix

    exe = Path(get_package_prefix("athena_ros")) / "lib" / "athena_ros" / "recorder"
    rec_log = open(log, "w")  # noqa: SIM115
    recorder = subprocess.Popen([str(exe), "--ros-args", *params], env=env, stdout=rec_log,
                                stderr=subprocess.STDOUT, start_new_session=True)
    return recorder, rec_log


def _start_beside(work: Path, env: dict, beside_opts: tuple[int, str]) -> subprocess.Popen:
    """The curate + fine-tune job beside the recorder (niceness, scheduling policy), once it
    has run 5 s; RuntimeError if it ended by then."""
    job = beside_job.start(work / "beside", env, *beside_opts)
    time.sleep(5.0)
    if job.poll() is not None:
        raise RuntimeError("the curate + fine-tune job beside the recorder did not start "
                           f"(see {work / 'beside' / 'beside.log'})")
    return job


def _run_name(rate: float, qos: str, beside: bool, nice: int, publishers: str) -> str:
    pubs = "" if publishers == "profile" else "_" + Path(publishers).stem
    return (f"r{rate:g}_{qos}_{'beside' if beside else 'alone'}" + (f"_nice{nice}" if nice else "")
            + pubs)


def _one(rate: float, qos: str, beside: bool, seconds: float, work: Path, env: dict,
         node, executor, nice: int = 0, beside_opts: tuple[int, str] = (10, "other"),
         publishers: str = "profile", recorder_dds: str = "profile",
         keep_bags: bool = False, stall: tuple[float, float] | None = None,
         publisher_stops: bool = False) -> dict:
    from athena_msgs.srv import StartEpisode, StopEpisode

    from .loadgen import publisher_env

    name = _run_name(rate, qos, beside, nice, publishers) + (
        "" if recorder_dds == "profile" else "_rec_" + Path(recorder_dds).stem)
    bags, logs = work / "bags", work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(bags, ignore_errors=True)  # a killed earlier run's bags
    bags.mkdir(parents=True)
    check_free_space(bags, _bytes_per_run(rate, seconds), f"the {name} run")
    recorder, rec_log = _start_recorder(logs / f"{name}_recorder.log",
                                        _recorder_params(bags, name, qos, nice),
                                        publisher_env(env, recorder_dds))
    job = _start_beside(work, env, beside_opts) if beside else None
    threads = None
    gen = None
    stalls = threading.Event()
    try:
        started = _call(node, executor, StartEpisode, "/recorder/start_episode",
                        StartEpisode.Request(task="bench", kind="demo"))
        if not started.success:
            raise RuntimeError(f"start_episode: {started.message}")
        if job is not None:
            time.sleep(3.0)  # let the job get going
        pub_json = work / f"{name}_published.json"
        stop_file = work / f"{name}_stop"
        stop_file.unlink(missing_ok=True)
        ends = (["--seconds", str(seconds + 60.0), "--stop-file", str(stop_file)]
                if publisher_stops else ["--seconds", str(seconds + 3.0)])
        gen = subprocess.Popen(
            [sys.executable, "-m", "athena_ros.bench.loadgen", "--rate", str(rate), "--qos", qos,
             *ends, "--out", str(pub_json)],
            env=publisher_env(env, publishers), stdout=subprocess.PIPE, text=True,
            start_new_session=True)
        assert gen.stdout is not None
        if gen.stdout.readline().strip() != "publishing":
            raise RuntimeError("the load generator did not start")
        load0, cpu0, t0 = os.getloadavg()[0], _cpu_s(recorder.pid), time.monotonic()
        if stall:
            threading.Thread(target=_stall, args=(recorder.pid, *stall, stalls),
                             daemon=True).start()
        time.sleep(seconds)
        stalls.set()  # the stop request finds the recorder running
        request_ns = time.time_ns()
        cpu1, t1 = _cpu_s(recorder.pid), time.monotonic()
        if job is not None:
            if job.poll() is not None:
                raise RuntimeError("the job beside the recorder failed during the run (see "
                                   f"{work / 'beside' / 'beside.log'})")
            threads = _threads_of_group(job.pid)
        if publisher_stops:  # told once the request is on its way; it stops 0.3 s later
            threading.Timer(0.05, stop_file.touch).start()
        stopped = _call(node, executor, StopEpisode, "/recorder/stop_episode",
                        StopEpisode.Request(episode_id=started.episode_id), timeout=120)
        stop_s = time.monotonic() - t1
        gen.wait(timeout=60)
        load1 = os.getloadavg()[0]
        if job is not None:  # not beside the read-back
            os.killpg(job.pid, 9)
            job.wait(timeout=30)
        if not stopped.success:
            raise RuntimeError(f"stop_episode: {stopped.message}")
        sent = json.loads(pub_json.read_text())
        published = sent["published"]
        _await_recount(Path(stopped.message), recorder)
        seqs, latency, custom, size = read_bag(Path(stopped.message))
    finally:
        stalls.set()
        for proc in (gen, job, recorder):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, 2 if proc is recorder else 9)
                proc.wait(timeout=30)
        rec_log.close()
        if not keep_bags:
            shutil.rmtree(bags / name, ignore_errors=True)
    topics = topic_truth(published, seqs, latency, custom, request_ns,
                         sent.get("writer_dropped"))
    return {
        "name": name, "rate_hz": rate, "qos": qos, "beside": beside, "seconds": seconds,
        "recorder_nice": nice, "publishers": publishers, "recorder_dds": recorder_dds,
        "publisher_stops": publisher_stops,
        "recorder_stalls": list(stall or ()),
        "recorder_warnings": custom.get("athena.warnings", ""),
        "topics": topics, "lost_total": sum(t["lost"] for t in topics.values()),
        "MB_per_s": round(size / 1e6 / seconds, 1), "recorder_cpu": round(
            (cpu1 - cpu0) / (t1 - t0), 2), "stop_s": round(stop_s, 2),
        "loadavg": [round(load0, 1), round(load1, 1)],
        **({"beside_threads": threads, "beside_cycles": beside_job.cycles(work / "beside"),
            "beside_nice": beside_opts[0], "beside_sched": beside_opts[1]} if beside else {}),
    }


def subheading(seconds: float, qoses: list[str], publishers: list[str] = ("profile",),
               publisher_stops: bool = False) -> str:
    pubs = "" if list(publishers) == ["profile"] else f", publishers {', '.join(publishers)}"
    stops = ", the publisher stops with the demo" if publisher_stops else ""
    return f"{seconds:g} s per run, camera QoS {', '.join(qoses)}{pubs}{stops}"


def run(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from athena_ros.nodes.common import use_dds_profile

    if args.quick:
        args.seconds, args.rates, args.qos, args.beside_curation = 10.0, "30", "reliable", "no"
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(101 + os.getpid() % 100))
    os.environ.setdefault("ROS_LOG_DIR", str(work / "ros_log"))
    os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    use_dds_profile()
    env = dict(os.environ)
    rates = [float(x) for x in args.rates.split(",")]
    qoses = args.qos.split(",")
    besides = {"no": [False], "yes": [True], "both": [False, True]}[args.beside_curation]
    publishers = args.publishers.split(",")
    stall = tuple(float(x) for x in args.stall_recorder.split(",")) if args.stall_recorder \
        else None
    shutil.rmtree(work / "bags", ignore_errors=True)  # a killed earlier bench's bags
    try:
        from .loadgen import publisher_env

        for p in [*publishers, args.recorder_dds]:
            publisher_env(env, p)  # refuses a bad --publishers before anything starts
        check_free_space(work, _bytes_per_run(max(rates), args.seconds),
                         f"the longest run ({max(rates):g} Hz, {args.seconds:g} s)")
        if True in besides:
            print("bench recorder: preparing the curate + fine-tune job ...", flush=True)
            (work / "beside").mkdir(exist_ok=True)
            beside_job.prepare(work / "beside", env)
    except (RuntimeError, ValueError) as exc:
        print(f"bench recorder: {exc}")
        return 2
    rclpy.init(args=[])
    node = rclpy.create_node("bench_recorder_client")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    runs, failed = [], None
    try:
        for beside, qos, rate, pubs in ((b, q, r, p) for b in besides for q in qoses
                                        for r in rates for p in publishers):
            what = f"{rate:g} Hz {qos} beside={beside} publishers={pubs}"
            print(f"bench recorder: {what} ...", flush=True)
            try:
                result = _one(rate, qos, beside, args.seconds, work, env, node, executor,
                              args.recorder_nice, (args.beside_nice, args.beside_sched), pubs,
                              args.recorder_dds, args.keep_bags, stall,
                              args.publisher_stops)
            except RuntimeError as exc:  # refused for space, a failed service, a dead job
                failed = f"bench recorder: {what}: {exc}"
                print(failed, flush=True)
                break
            print(json.dumps(result), flush=True)
            runs.append(result)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    megabytes = int(min(2000, 111 * args.seconds))
    ceilings = None
    if not (args.no_ceilings or failed):
        check_free_space(work, megabytes * 1_000_000, "the ceilings")
        ceilings = measure_ceilings(work, megabytes)
    payload = {**common.header(common.command_line()), "seconds": args.seconds, "runs": runs,
               "ceilings": ceilings,
               "note": f"machine shared with other jobs: load average {os.getloadavg()[0]:.1f}"}
    common.write_json(args.out, payload)
    if failed:
        return 1  # the partial runs are in --out; RESULTS.md is left alone
    if args.results:  # one subsection per episode length and QoS set: runs of both stay
        heading = HEADING if publishers == ["profile"] else HEADING_PUBLISHERS
        common.update_subsection(args.results, heading,
                                 subheading(args.seconds, qoses, publishers,
                                            args.publisher_stops), render(payload))
    return 0
