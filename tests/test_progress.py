"""Progress bars on reading, featurizing and training; quiet under --no-progress and in nodes."""

from __future__ import annotations

from pathlib import Path

import pytest

from athena_ros import progress
from athena_ros.cli import main as cli
from tests.policy_helpers import write_synthetic_dataset


def test_bars_show_and_no_progress_silences_them(tmp_path: Path, capsys) -> None:
    ds = write_synthetic_dataset(tmp_path, "ds", per_task=2, length=30)
    capsys.readouterr()
    assert cli(["curate", "--bags", str(ds), "--method", "tss", "--out",
                str(tmp_path / "a.json")]) == 0
    assert "read ds" in capsys.readouterr().err
    assert cli(["curate", "--bags", str(ds), "--method", "tss", "--no-progress", "--out",
                str(tmp_path / "b.json")]) == 0
    err = capsys.readouterr().err
    assert "read ds" not in err and "%|" not in err
    assert cli(["train", "--bags", str(ds), "--out", str(tmp_path / "ckpt"), "--preset",
                "tiny", "--steps", "3", "--batch-size", "8", "--horizon", "8",
                "--execute", "4", "--no-progress"]) == 0
    assert "%|" not in capsys.readouterr().err
    assert cli(["inspect", str(ds)]) == 0 and progress.enabled() == progress.DEFAULT


def test_a_benchmark_takes_no_progress_before_or_after_its_name() -> None:
    from athena_ros.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["bench", "quality", "--tiny", "--no-progress"]).no_progress
    assert parser.parse_args(["bench", "--no-progress", "quality", "--tiny"]).no_progress
    assert not parser.parse_args(["bench", "quality", "--tiny"]).no_progress


def test_the_quality_benchmarks_job_processes_take_the_parents_switch() -> None:
    """`bench quality --no-progress` reaches its spawned jobs (their bars were on before)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from athena_ros.bench.quality_curations import init_process

    for bars in (False, True):
        with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=init_process,
                                 initargs=(bars,)) as pool:
            assert pool.submit(progress.enabled).result(timeout=120) is bars


_ORPHAN_SCRIPT = """
import multiprocessing as mp, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from athena_ros.bench.quality_curations import init_process
from athena_ros.policy import evaluate
from athena_ros.policy.checkpoint import save_checkpoint
from athena_ros.policy.config import PolicyConfig
from athena_ros.policy.model import FlowMatchingPolicy

def job(path):
    open(path, "w").write(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    pid_file, kind = sys.argv[1:]
    if kind == "job":
        init, args = init_process, (False,)
    else:  # an evaluation worker, as evaluate() starts it, of an untrained checkpoint
        ckpt = save_checkpoint(pid_file + ".ckpt", FlowMatchingPolicy(
            PolicyConfig(tasks=["lift_left"])), {})
        init, args = evaluate._init_worker, (str(ckpt), None, 1, None)
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=init,
                             initargs=args) as pool:
        pool.submit(job, pid_file).result()
"""


@pytest.mark.parametrize("kind", ["job", "evaluation"])
def test_a_killed_quality_benchmark_leaves_no_job_running(tmp_path, kind: str) -> None:
    """SIGTERM to `bench quality`'s process ends its job processes and an evaluation's workers
    too (they used to run on, training or rolling out beside a resumed run)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    script, pid_file = tmp_path / "bench.py", tmp_path / "job.pid"
    script.write_text(_ORPHAN_SCRIPT)
    repo = str(Path(__file__).resolve().parents[1])
    parent = subprocess.Popen([sys.executable, str(script), str(pid_file), kind],
                              env={**os.environ, "PYTHONPATH": repo})
    deadline = time.monotonic() + 120
    while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.2)
    job = int(pid_file.read_text())
    parent.send_signal(signal.SIGTERM)
    parent.wait(timeout=30)
    deadline = time.monotonic() + 30
    while Path(f"/proc/{job}").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    alive = Path(f"/proc/{job}").exists() and "Z" not in Path(f"/proc/{job}/stat").read_text(
        ).split()[2]
    if alive:
        os.kill(job, signal.SIGKILL)
    assert not alive, "the job process outlived its killed parent"
