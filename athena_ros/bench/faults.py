"""``athena-ros bench faults``: curation under SIGKILLs and concurrent runs.

On a small simulator dataset (scripted demos, a tiny policy trained on them, its labeled
rollouts) an uninterrupted ``athena-ros curate`` is the reference. Then, ``--kills`` times,
a run into an empty feature store and report directory is killed with SIGKILL at a random
moment, alternately a random time within the reference's wall time and a random write point
(:func:`athena_ros.atomic.fault_point`: before or after a temporary is renamed, in
the feature store or the report), and rerun uninterrupted on what it left. A rerun is
identical when its result JSON (less ``seconds`` and ``featurized``, which describe the run),
its plots and every feature-store file equal the reference's byte for byte; also counted: the
episodes the rerun reused from the killed run. Then ``--concurrent`` times two runs start at
once on one store and one report directory: both must finish with the reference's result, and
the lock must let each episode be featurized once.

Last, ``--flood`` Curate requests within ``--flood-seconds`` go to a curator node started as
``ros2 run`` does on the same dataset (every fifth one malformed;
:func:`athena_ros.bench.flood.run_flood`): how many were answered, accepted, refused as busy or
malformed, and the worst and median time to an answer.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from athena_ros.atomic import KILL_ENV, TRACE_ENV

from . import common

logger = logging.getLogger(__name__)
HEADING = "Curation under faults"
VOLATILE = ("seconds", "featurized", "timings")  # describe the run, not its result
SMALL_CONFIG = ("projection: {k_in: 8, k_out: 8}\nfeaturize: {num_draws: 2}\n"
                "hessian: {rank: 16, oversampling: 8}\n")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    common.add_common_arguments(parser, "faults")
    parser.add_argument("--kills", type=int, default=20, help="SIGKILLed runs, each rerun.")
    parser.add_argument("--concurrent", type=int, default=2,
                        help="Trials of two runs at once on one store and report directory.")
    parser.add_argument("--episodes", type=int, default=3, help="Demos per task (2 tasks).")
    parser.add_argument("--method", default="athena", help="Curation method.")
    parser.add_argument("--flood", type=int, default=50,
                        help="Curate requests sent to a curator node (0: no flood).")
    parser.add_argument("--flood-seconds", type=float, default=10.0,
                        help="Seconds over which the flood's requests are sent.")
    parser.add_argument("--seed", type=int, default=0, help="Seed of the kill moments.")
    parser.add_argument("--work-dir", default="build/bench/faults",
                        help="Dataset (kept and reused) and the runs' stores and reports.")


def result_digest(result_json: Path) -> str:
    """SHA-256 of a curation result without its :data:`VOLATILE` fields (canonical JSON)."""
    data = json.loads(result_json.read_text(encoding="utf8"))
    for key in VOLATILE:
        data.pop(key, None)
    data.get("config", {}).get("store", {}).pop("root", None)  # where this run's cache is
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def file_digests(root: Path, suffixes: tuple[str, ...] = (".npy", ".json", ".png")
                 ) -> dict[str, str]:
    """Relative path -> SHA-256 of every file under ``root`` ending in ``suffixes``; the
    result JSON itself is left out (compare it with :func:`result_digest`)."""
    def wanted(p: Path) -> bool:
        result = p.suffix == ".json" and p.name.startswith("curation_")
        return p.is_file() and p.suffix in suffixes and not result

    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if wanted(p)}


def temporaries(root: Path) -> list[str]:
    """Temporary files (of a writer that died, or still writing) under ``root``."""
    return sorted(str(p.relative_to(root)) for p in root.rglob(".*.tmp"))


def curate_command(bags: Path, checkpoint: Path, config: Path, out: Path, cache: Path,
                   method: str = "athena") -> list[str]:
    """``athena-ros curate`` into the report ``out`` (a directory or FILE.json) and ``cache``."""
    return [sys.executable, "-m", "athena_ros.cli", "curate", "--bags", str(bags),
            "--checkpoint", str(checkpoint), "--config", str(config), "--method", method,
            "--ratio", "0.5", "--out", str(out), "--cache-dir", str(cache), "--threads", "1"]


def start(cmd: list[str], kill_at: str | None = None, trace: Path | None = None,
          log_path: Path | None = None) -> subprocess.Popen:
    """Start ``cmd`` with the kill point ``kill_at`` (``[NAME:]K``) and a fault trace."""
    env = {k: v for k, v in os.environ.items() if k not in (KILL_ENV, TRACE_ENV)}
    if kill_at:
        env[KILL_ENV] = kill_at
    if trace:
        env[TRACE_ENV] = str(trace)
    if log_path is None:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.STDOUT)
    with open(log_path, "w") as out:  # the child keeps its own descriptor
        return subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)


def store_state(run_dir: Path) -> dict[str, int]:
    """Complete entries (sidecars) and temporaries a run left."""
    cache = run_dir / "features"
    entries = [p for p in cache.rglob("*.json") if p.name != "manifest.json"] if cache.exists() \
        else []
    return {"entries": len(entries), "temporaries": len(temporaries(run_dir))}


def _prepare(work: Path, episodes: int) -> tuple[Path, Path, Path]:
    """The dataset, checkpoint and config (made once; reused while the work dir is kept),
    made by the verbs as a user runs them (``python -m athena_ros.cli``)."""
    bags, ckpt, config = work / "bags" / "faults", work / "policy", work / "influence.yaml"
    done = work / "prepared.json"
    if not done.exists():
        shutil.rmtree(work / "bags", ignore_errors=True)
        tasks = ["lift_right", "lift_left"]
        steps = [["record-sim", "--tasks", *tasks, "--episodes", str(episodes), "--out",
                  str(bags)],
                 ["train", "--bags", str(bags), "--out", str(ckpt), "--preset", "tiny",
                  "--steps", "40", "--no-progress"],
                 ["eval", "--checkpoint", str(ckpt), "--tasks", *tasks, "--episodes", "2",
                  "--workers", "1", "--save-rollouts", str(bags), "--no-progress"]]
        for argv in steps:
            if subprocess.run([sys.executable, "-m", "athena_ros.cli", *argv],
                              check=False).returncode != 0:
                raise RuntimeError(f"bench faults: preparing the dataset failed at {argv[0]}")
        config.write_text(SMALL_CONFIG)
        done.write_text(json.dumps({"bags": str(bags), "checkpoint": str(ckpt)}))
    return bags, ckpt, config


def _reference(cmd: Callable[[Path], list[str]], work: Path, method: str) -> dict[str, Any]:
    ref = work / "reference"
    shutil.rmtree(ref, ignore_errors=True)
    ref.mkdir(parents=True)
    trace = ref / "trace.txt"
    t0 = time.monotonic()
    rc = start(cmd(ref), trace=trace, log_path=work / "reference.log").wait()
    wall = time.monotonic() - t0
    if rc != 0:
        raise RuntimeError(f"bench faults: the reference run failed ({work / 'reference.log'})")
    points = trace.read_text().split()
    return {"dir": ref, "wall_s": wall, "points": len(points),
            "result": result_digest(ref / "report" / f"curation_{method}.json"),
            "files": file_digests(ref)}


def _same(run_dir: Path, ref: dict[str, Any], method: str) -> bool:
    result = run_dir / "report" / f"curation_{method}.json"
    return (result.exists() and result_digest(result) == ref["result"]
            and file_digests(run_dir) == ref["files"] and not temporaries(run_dir))


def _kill_trial(k: int, rng: random.Random, cmd: Callable[[Path], list[str]], work: Path,
                ref: dict[str, Any], method: str) -> dict[str, Any]:
    run_dir = work / f"kill{k:03d}"
    shutil.rmtree(run_dir, ignore_errors=True)
    run_dir.mkdir(parents=True)
    row: dict[str, Any] = {"trial": k}
    if k % 2 == 0:  # a random moment of the run
        row["mode"] = "time"
        row["at_s"] = round(rng.uniform(0.05, 0.95) * ref["wall_s"], 2)
        proc = start(cmd(run_dir))
        try:
            proc.wait(timeout=row["at_s"])
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
        rc = proc.wait()
    else:  # a random write point
        row["mode"] = "point"
        row["at_point"] = rng.randint(1, ref["points"])
        rc = start(cmd(run_dir), kill_at=str(row["at_point"])).wait()
    row["killed"] = rc == -signal.SIGKILL
    row.update(store_state(run_dir))
    log_path = run_dir / "rerun.log"
    rerun_rc = start(cmd(run_dir), log_path=log_path).wait()
    result = run_dir / "report" / f"curation_{method}.json"
    featurized = json.loads(result.read_text())["featurized"] if result.exists() else None
    row.update(rerun_rc=rerun_rc, rerun_featurized=featurized,
               identical=rerun_rc == 0 and _same(run_dir, ref, method))
    logger.info("kill %d: %s", k, row)
    return row


def _concurrent_trial(k: int, bags: Path, ckpt: Path, config: Path, work: Path,
                      ref: dict[str, Any], method: str) -> dict[str, Any]:
    run_dir = work / f"concurrent{k:02d}"
    shutil.rmtree(run_dir, ignore_errors=True)
    (run_dir / "report").mkdir(parents=True)
    procs = [start(curate_command(bags, ckpt, config, run_dir / "report" / f"{n}.json",
                                  run_dir / "features", method),
                   log_path=run_dir / f"{n}.log") for n in ("a", "b")]
    rcs = [p.wait() for p in procs]
    own = [run_dir / "report" / f"{n}.json" for n in ("a", "b")]
    results = [result_digest(p) if p.exists() else None for p in own]
    featurized = [json.loads(p.read_text())["featurized"] if p.exists() else None for p in own]
    for p in own:
        p.unlink(missing_ok=True)  # the report directory then holds what the reference's does
    row = {"trial": k, "rcs": rcs, "featurized": featurized,
           "identical": rcs == [0, 0] and results == [ref["result"]] * 2
           and _same(run_dir, ref, method)}
    logger.info("concurrent %d: %s", k, row)
    return row


def _flood(args: argparse.Namespace, bags: Path, work: Path) -> dict[str, Any] | None:
    """The request flood of a curator node on ``bags`` (``random``: no checkpoint needed),
    on a localhost-only ROS domain of this process's own."""
    if args.flood <= 0:
        return None
    from athena_ros.bench.flood import run_flood

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    os.environ.setdefault("ROS_LOG_DIR", str(work / "ros_log"))
    os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)  # where `ros2 run` finds the node
    result = run_flood(bags.parent, bags.name, work / "flood", n=args.flood,
                       seconds=args.flood_seconds)
    row = result.to_dict()
    row.pop("accepted_ids", None)
    logger.info("flood: %s", row)
    return row


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.quick:  # a smoke run: its figures do not replace the section's
        args.kills, args.concurrent, args.episodes, args.results = 2, 1, 2, ""
        args.flood, args.flood_seconds = min(args.flood, 10), 2.0
        args.work_dir = str(Path(args.out).parent / "faults_quick")
    work = Path(args.work_dir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    bags, ckpt, config = _prepare(work, args.episodes)

    def cmd(run_dir: Path) -> list[str]:
        return curate_command(bags, ckpt, config, run_dir / "report", run_dir / "features",
                              args.method)

    t0 = time.monotonic()
    ref = _reference(cmd, work, args.method)
    rng = random.Random(args.seed)
    kills = [_kill_trial(k, rng, cmd, work, ref, args.method) for k in range(args.kills)]
    concurrent = [_concurrent_trial(k, bags, ckpt, config, work, ref, args.method)
                  for k in range(args.concurrent)]
    flood = _flood(args, bags, work)
    payload = {**common.header(common.command_line()), "method": args.method,
               "dataset": str(bags), "reference_wall_s": round(ref["wall_s"], 2),
               "write_points": ref["points"], "feature_files": len(ref["files"]),
               "kills": kills, "concurrent": concurrent, "flood": flood,
               "bench_s": round(time.monotonic() - t0, 1)}
    common.write_json(args.out, payload)
    if args.results:
        common.update_section(args.results, HEADING, report(payload))
    ok = all(r["identical"] for r in kills + concurrent)
    if flood is not None:
        ok = ok and flood["answered"] == flood["sent"] and not flood["unexpected"]
    return 0 if ok else 1


def _flood_line(f: dict[str, Any] | None) -> str:
    if not f:
        return "- Request flood of the curator node: not run (`--flood 0`)."
    return (f"- Request flood of the curator node: {f['answered']} of {f['sent']} requests "
            f"answered ({f['accepted']} queued, {f['refused_busy']} refused as busy, "
            f"{f['refused_malformed']} malformed ones refused); worst time to an answer "
            f"{f['worst_answer_s']} s, median {f['median_answer_s']} s"
            + (f"; unexpected: {f['unexpected']}" if f["unexpected"] else "") + ".")


def report(p: dict[str, Any]) -> str:
    """The RESULTS.md section of a :func:`run` payload."""
    kills, conc = p["kills"], p["concurrent"]
    killed = [r for r in kills if r["killed"]]
    rows = [[r["trial"], r["mode"], r.get("at_s", r.get("at_point")),
             "yes" if r["killed"] else "no (finished first)", r["entries"], r["temporaries"],
             r["rerun_featurized"], "yes" if r["identical"] else "**NO**"] for r in kills]
    text = [
        f"Command: `{p['command']}` ({p['machine']}, {p['date']}); method {p['method']}, "
        f"dataset `{p['dataset']}`. The uninterrupted reference took "
        f"{p['reference_wall_s']} s (process start included) and passed {p['write_points']} "
        f"write points; it wrote {p['feature_files']} store and plot files.",
        "",
        f"- Kills: {len(killed)} of {len(kills)} runs were SIGKILLed before they finished; "
        f"{sum(r['identical'] for r in kills)} of {len(kills)} reruns were identical to the "
        "reference (result JSON less `seconds`/`featurized`, plots and every feature-store "
        "file byte for byte, no temporary left).",
        f"- Concurrent: {sum(r['identical'] for r in conc)} of {len(conc)} pairs of runs on "
        "one store and one report directory both finished with the reference's result; "
        f"episodes featurized per pair (a, b): {[r['featurized'] for r in conc]}.",
        _flood_line(p.get("flood")),
        "",
        "Per kill: mode (a random time in s, or the k-th write point), whether the kill landed, "
        "store entries and temporaries it left, episodes the rerun featurized (the rest it "
        "reused), and whether the rerun was identical.",
        "",
        common.markdown_table(["trial", "mode", "at", "killed", "entries left",
                               "temporaries left", "rerun featurized", "identical"], rows),
    ]
    return "\n".join(text)
