"""The job beside the recorder in ``bench recorder``: curate, then fine-tune, again and again.

What the curator and finetuner nodes do, as separate processes with their defaults (nice 10,
one torch thread): ``athena-ros curate`` (ATHENA with MII, Eqs. 2-6) over a small sim dataset
of demos and labeled rollouts, then ``athena-ros train`` (preset small, as the finetuner) on
the demos it kept. :func:`prepare` makes the dataset and the checkpoint the curation scores
with, once, before any timed run. The loop lowers its own priority before anything starts a
thread (Linux niceness and scheduling policy are per thread; threads and children created
afterwards inherit them), so every torch thread of every cycle runs niced.

    python -m athena_ros.bench.beside --work DIR [--nice 10] [--sched other|batch|idle]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

TASKS = ("lift_left", "lift_right")
SCHEDULERS = {"other": os.SCHED_OTHER, "batch": os.SCHED_BATCH, "idle": os.SCHED_IDLE}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "athena_ros.cli", *args]


def prepare(work: Path, env: dict) -> None:
    """Demos (4 per task), a base checkpoint trained on them and 2 labeled rollouts per task of
    it, in ``work``; made once (nice 19: not measured), kept between runs."""
    data, base = work / "dataset", work / "base_ckpt"
    if (work / "prepared").is_file():
        return
    steps = [
        _cli("record-sim", "--tasks", *TASKS, "--episodes", "4", "--out", str(data)),
        _cli("train", "--bags", str(data), "--out", str(base), "--steps", "150",
             "--threads", "1", "--no-progress"),
        _cli("eval", "--checkpoint", str(base), "--tasks", *TASKS, "--episodes", "2",
             "--workers", "1", "--save-rollouts", str(data), "--no-progress"),
    ]
    with open(work / "prepare.log", "w") as log:
        for cmd in steps:
            if subprocess.run(["nice", "-n", "19", *cmd], env=env, stdout=log,
                              stderr=subprocess.STDOUT).returncode:
                raise RuntimeError(f"preparing the job beside failed: {' '.join(cmd[2:])} "
                                   f"(see {work / 'prepare.log'})")
    (work / "prepared").write_text("ok\n")


def start(work: Path, env: dict, nice: int = 10, sched: str = "other") -> subprocess.Popen:
    """The loop in its own process group (stdout: one JSON line per finished stage)."""
    log = open(work / "beside.log", "w")  # noqa: SIM115 (the child holds it)
    try:
        return subprocess.Popen(
            [sys.executable, "-m", "athena_ros.bench.beside", "--work", str(work),
             "--nice", str(nice), "--sched", sched],
            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    finally:
        log.close()


def cycles(work: Path) -> dict[str, int]:
    """Curations and fine-tunings the loop finished, from its log."""
    counts = {"curate": 0, "train": 0}
    try:
        lines = (work / "beside.log").read_text().splitlines()
    except OSError:
        return counts
    for line in lines:
        if line.startswith("{"):
            stage = json.loads(line).get("stage")
            if stage in counts:
                counts[stage] += 1
    return counts


def lower_priority(nice: int, sched: str) -> None:
    """This thread's (hence every later thread's and child's) niceness and policy, and this
    session's autogroup nice, as the curator and finetuner nodes set theirs."""
    from athena_ros.nodes.autogroup import lower_session_priority

    os.nice(nice)
    print(json.dumps({"stage": "priority", "session": lower_session_priority(nice)}), flush=True)
    if sched != "other":
        os.sched_setscheduler(0, SCHEDULERS[sched], os.sched_param(0))


def loop(work: Path) -> None:
    data, base = work / "dataset", work / "base_ckpt"
    report, kept_file = work / "curation.json", work / "kept.txt"
    while True:
        # every cycle does the whole work: no cached features, a fresh checkpoint
        shutil.rmtree(work / "features_cache", ignore_errors=True)
        shutil.rmtree(work / "finetuned", ignore_errors=True)
        t0 = time.monotonic()
        subprocess.run(_cli("curate", "--bags", str(data), "--checkpoint", str(base),
                            "--method", "athena", "--ratio", "0.25", "--threads", "1",
                            "--cache-dir", str(work / "features_cache"), "--out", str(report)),
                       check=True, stdout=subprocess.DEVNULL)
        kept = [d["episode_id"] for d in json.loads(report.read_text())["demos"] if d["kept"]]
        kept_file.write_text("\n".join(kept) + "\n")
        print(json.dumps({"stage": "curate", "kept": len(kept),
                          "s": round(time.monotonic() - t0, 1)}), flush=True)
        t0 = time.monotonic()
        subprocess.run(_cli("train", "--bags", str(data), "--episodes", str(kept_file),
                            "--out", str(work / "finetuned"), "--steps", "300", "--threads", "1",
                            "--no-progress"), check=True, stdout=subprocess.DEVNULL)
        print(json.dumps({"stage": "train", "steps": 300,
                          "s": round(time.monotonic() - t0, 1)}), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True, help="prepared work directory")
    parser.add_argument("--nice", type=int, default=10, help="niceness (the nodes' default)")
    parser.add_argument("--sched", choices=sorted(SCHEDULERS), default="other",
                        help="Linux scheduling policy: other (normal), batch or idle")
    args = parser.parse_args()
    lower_priority(args.nice, args.sched)
    loop(args.work)


if __name__ == "__main__":
    main()
