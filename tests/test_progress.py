"""Progress bars on reading, featurizing and training; quiet under --no-progress and in nodes."""

from __future__ import annotations

from pathlib import Path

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
