"""Curation under faults: SIGKILL at exact write points, two runs at once, a full disk.

Every killed ``athena-ros curate`` is a real process killed by SIGKILL (its own, at the k-th
write point of ``ATHENA_ROS_KILL_AT``); its rerun on what it left must equal an uninterrupted
run byte for byte: the result JSON (less ``seconds`` and ``featurized``, which describe the
run), the plots and every feature-store file. A kill inside a store write dies holding that
entry's lock: the rerun not blocking on it shows that the kernel released it.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import signal
import time
from pathlib import Path

import pytest

from athena_ros.atomic import locked
from athena_ros.bench.faults import (
    curate_command,
    file_digests,
    result_digest,
    start,
    temporaries,
)
from athena_ros.cli import main as cli
from tests import bad_datasets as B
from tests.test_bad_input import tiny_checkpoint  # noqa: F401 (fixture)

METHOD = "athena"
EPISODES = 8  # 4 demos + 4 rollouts
# min_free_mb 0: the full-disk tests fill a 1 MiB disk, below the recorder's reserve
CONFIG = ("projection: {k_in: 4, k_out: 4}\nfeaturize: {num_draws: 1}\n"
          "hessian: {rank: 8, oversampling: 4}\nstore: {min_free_mb: 0}\n")


@pytest.fixture(scope="module")
def setup(tmp_path_factory, tiny_checkpoint: Path) -> dict:  # noqa: F811
    """A tiny dataset, its config and the reference: one uninterrupted run."""
    root = tmp_path_factory.mktemp("faults")
    bags = root / "bags" / "ds"
    B.good_dataset(bags, demos_per_task=2, rollouts_per_task=2)
    config = root / "influence.yaml"
    config.write_text(CONFIG)
    ref = root / "reference"
    assert cli(_argv(bags, tiny_checkpoint, config, ref)) == 0
    return {"bags": bags, "ckpt": tiny_checkpoint, "config": config, "ref": ref,
            "result": result_digest(_result(ref)), "files": file_digests(ref)}


def _argv(bags: Path, ckpt: Path, config: Path, run_dir: Path) -> list[str]:
    return curate_command(bags, ckpt, config, run_dir / "report", run_dir / "features",
                          METHOD)[3:]  # without `python -m athena_ros.cli`


def _result(run_dir: Path) -> Path:
    return run_dir / "report" / f"curation_{METHOD}.json"


def _assert_like_reference(run_dir: Path, setup: dict) -> None:
    assert result_digest(_result(run_dir)) == setup["result"]
    assert file_digests(run_dir) == setup["files"]
    assert temporaries(run_dir) == []


def _intact_entries(run_dir: Path, setup: dict) -> int:
    """Entries a later run would read as valid: each must equal the reference's files."""
    ref_files, files = setup["files"], file_digests(run_dir)
    entries = [p for p in (run_dir / "features").rglob("*.json") if p.name != "manifest.json"]
    for sidecar in entries:
        rel = str(sidecar.relative_to(run_dir))
        assert files[rel] == ref_files[rel], rel
        assert files[rel.replace(".json", ".npy")] == ref_files[rel.replace(".json", ".npy")]
    return len(entries)


@pytest.mark.parametrize("kill_at", [
    "store.npy.tmp:1",  # the first feature file complete as a temporary, not yet renamed
    "store.npy:3",  # the third episode's rows renamed, its sidecar not yet written
    "store.json.tmp:5",  # the fifth sidecar a temporary
    "store.json:6",  # six episodes complete
    "report.curation_athena_scores.png:1",  # between report files
    "report.curation_athena.json.tmp:1",  # the result JSON a temporary
])
def test_a_kill_at_a_write_point_reruns_to_the_uninterrupted_result(
        setup: dict, tmp_path: Path, kill_at: str) -> None:
    run_dir = tmp_path / "run"
    cmd = curate_command(setup["bags"], setup["ckpt"], setup["config"], run_dir / "report",
                         run_dir / "features", METHOD)
    assert start(cmd, kill_at=kill_at).wait(timeout=120) == -signal.SIGKILL
    complete = _intact_entries(run_dir, setup)
    if kill_at.startswith("report"):
        assert complete == EPISODES
    assert cli(_argv(setup["bags"], setup["ckpt"], setup["config"], run_dir)) == 0
    assert json.loads(_result(run_dir).read_text())["featurized"] == EPISODES - complete
    _assert_like_reference(run_dir, setup)


def test_a_damaged_entry_counts_as_missing_and_is_featurized_again(
        setup: dict, tmp_path: Path, caplog) -> None:
    run_dir = tmp_path / "run"
    shutil.copytree(setup["ref"], run_dir)
    npys = sorted((run_dir / "features").rglob("*.npy"))
    data = bytearray(npys[0].read_bytes())
    data[-3] ^= 0xFF  # a flipped byte in the rows: np.load reads it, the checksum does not
    npys[0].write_bytes(bytes(data))
    with npys[1].open("r+b") as fh:  # a torn file
        fh.truncate(npys[1].stat().st_size // 2)
    assert cli(_argv(setup["bags"], setup["ckpt"], setup["config"], run_dir)) == 0
    assert json.loads(_result(run_dir).read_text())["featurized"] == 2
    damaged = {r.getMessage().split("entry of episode ")[1].split(" ")[0]
               for r in caplog.records if "is damaged" in r.getMessage()}
    assert len(damaged) == 2, damaged
    _assert_like_reference(run_dir, setup)


def _blocked_on_flock() -> set[int]:
    """Pids waiting for an flock (Linux /proc/locks: the waiter's line has ``->``)."""
    pids = set()
    for line in Path("/proc/locks").read_text().splitlines():
        fields = line.split()
        if "->" in fields and fields[fields.index("->") + 1] == "FLOCK":
            pids.add(int(fields[fields.index("->") + 4]))
    return pids


def test_two_concurrent_curations_on_one_store_and_report_dir(setup: dict,
                                                              tmp_path: Path) -> None:
    """Both wait at the first entry (the test holds every entry's lock until both are
    there), then race for each entry: the locks let each be featurized once."""
    report, features = tmp_path / "report", tmp_path / "features"
    report.mkdir()
    held = contextlib.ExitStack()
    for lock in (setup["ref"] / "features").rglob("*.lock"):
        if lock.name != "manifest.lock":
            target = features / lock.relative_to(setup["ref"] / "features")
            target.parent.mkdir(parents=True, exist_ok=True)
            held.enter_context(locked(target))
    with held:
        procs = [start(curate_command(setup["bags"], setup["ckpt"], setup["config"],
                                      report / f"{n}.json", features, METHOD),
                       log_path=tmp_path / f"{n}.log") for n in "ab"]
        deadline = time.monotonic() + 120
        while not {p.pid for p in procs} <= _blocked_on_flock():
            assert time.monotonic() < deadline, "the runs never waited for an entry's lock"
            assert all(p.poll() is None for p in procs), "a run ended without the lock"
            time.sleep(0.05)
    assert [p.wait(timeout=180) for p in procs] == [0, 0], [
        (tmp_path / f"{n}.log").read_text()[-2000:] for n in "ab"]
    own = [report / f"{n}.json" for n in "ab"]
    assert [result_digest(p) for p in own] == [setup["result"]] * 2  # each equals a solo run
    assert sum(json.loads(p.read_text())["featurized"] for p in own) == EPISODES
    for p in own:
        p.unlink()
    _assert_like_reference(tmp_path, setup)


def test_a_full_disk_during_featurization_is_a_clear_error_and_the_rerun_succeeds(
        setup: dict, tmpfs: Path, capsys) -> None:
    need = sum(p.stat().st_blocks * 512 for p in (setup["ref"] / "features").rglob("*"))
    filler = tmpfs / "filler"
    filler.write_bytes(b"\0" * (shutil.disk_usage(tmpfs).free - need // 2))  # half fits
    argv = _argv(setup["bags"], setup["ckpt"], setup["config"], tmpfs)
    assert cli(argv) == 1
    out = capsys.readouterr().out
    assert "no space left on the device" in out and "free space and run again" in out, out
    assert "Traceback" not in out
    assert 0 < _intact_entries(tmpfs, setup) < EPISODES
    assert temporaries(tmpfs) == []  # a failed write removes its temporary
    assert not _result(tmpfs).exists()
    filler.unlink()
    assert cli(argv) == 0
    _assert_like_reference(tmpfs, setup)


def test_a_full_disk_while_writing_the_report_keeps_the_old_report(
        setup: dict, tmpfs: Path, capsys) -> None:
    run_dir = tmpfs
    shutil.copytree(setup["ref"] / "features", run_dir / "features")
    (run_dir / "report").mkdir()
    old = _result(run_dir)
    old.write_text("{}")
    filler = tmpfs / "filler"
    filler.write_bytes(b"\0" * (shutil.disk_usage(tmpfs).free - 8192))
    argv = _argv(setup["bags"], setup["ckpt"], setup["config"], run_dir)
    assert cli(argv) == 1
    out = capsys.readouterr().out
    assert "cannot write the curation report" in out and "free space" in out, out
    assert old.read_text() == "{}" and temporaries(run_dir) == []
    filler.unlink()
    assert cli(argv) == 0
    _assert_like_reference(run_dir, setup)

