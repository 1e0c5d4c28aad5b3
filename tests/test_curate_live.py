"""Curating a dataset that a recorder and a labeler are writing while it is read.

An episode still being recorded (the recorder's ``.recording`` marker present, or a data file
growing while it is read) is skipped with that reason, never read half-written. A label
written during a curation gives the old or the new label, whole, and the result says which
state it read (label, source and a digest of the facts).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from athena_ros.curation.job import curate
from athena_ros.episodes import facts as F
from athena_ros.episodes.labels import read_metadata
from athena_ros.episodes.reader import load_episodes
from athena_ros.episodes.recording import MARKER
from athena_ros.episodes.snapshot import facts_digest
from tests import bad_datasets as B
from tests.test_bad_input import small_config, tiny_checkpoint  # noqa: F401 (fixture)

ROLLOUT = f"rollout-{B.TASKS[0]}-0000"


@pytest.fixture()
def dataset(tmp_path: Path) -> Path:
    ds = tmp_path / "bags" / "ds"
    B.good_dataset(ds, demos_per_task=2, rollouts_per_task=2)
    return ds


def _background(code: str, *args: str) -> subprocess.Popen:
    """A separate process (no shared GIL) running ``code`` until it is stopped."""
    return subprocess.Popen([sys.executable, "-c", code, *args], cwd=Path(__file__).parents[1])


def test_episodes_being_recorded_are_skipped_with_the_reason(
        dataset: Path, tmp_path: Path, tiny_checkpoint: Path) -> None:  # noqa: F811
    marked = B.demo(dataset, f"demo-{B.TASKS[0]}-0009", B.TASKS[0], seed=9)
    (marked / MARKER).write_text(json.dumps({"episode_id": marked.name}))  # metadata written,
    # marker not yet removed: the recorder's last step of stop()
    unfinished = shutil.copytree(dataset / f"demo-{B.TASKS[1]}-0000",
                                 dataset / f"demo-{B.TASKS[1]}-0008")
    (unfinished / "metadata.yaml").unlink()  # still writing: no metadata yet
    growing = B.demo(dataset, f"demo-{B.TASKS[1]}-0007", B.TASKS[1], seed=7)
    mcap = next(growing.glob("*.mcap"))
    writer = _background(
        "import sys, time\n"
        "f = open(sys.argv[1], 'ab')\n"
        "while True:\n    f.write(b'\\0' * 64); f.flush(); time.sleep(0.0002)\n", str(mcap))
    try:
        size = mcap.stat().st_size
        while mcap.stat().st_size == size:  # the writer is running
            time.sleep(0.01)
        outcome = curate(dataset, "athena", 0.5, tiny_checkpoint,
                         small_config(tmp_path / "features"))
    finally:
        writer.kill()
        writer.wait()
    def reason(bag: Path) -> str:
        return next(s for s in outcome.skipped if f"{bag}/" in s or s.startswith(f"{bag}:"))

    assert "still being recorded (.recording marker present)" in reason(marked)
    assert "missing (episode incomplete" in reason(unfinished)
    assert "changed while it was read (still being recorded?)" in reason(growing)
    used = {d.episode_id for d in outcome.demos}
    assert used == {f"demo-{t}-{i:04d}" for t in B.TASKS for i in range(2)}


LABELER = """
import json, sys, time
from pathlib import Path
from athena_ros.episodes.labels import read_metadata, set_label
from athena_ros.episodes.snapshot import facts_digest
bag, log = Path(sys.argv[1]), open(sys.argv[2], "a")
k = 0
while True:
    k += 1
    set_label(bag, k % 2 == 0, "auto", note=f"relabel {k}")
    custom = read_metadata(bag)["custom_data"]
    log.write(json.dumps([custom["athena.label"], facts_digest(custom)]) + "\\n")
    log.flush()
    time.sleep(0.002)
"""


def test_a_label_written_during_a_curation_is_read_old_or_new_and_recorded(
        dataset: Path, tmp_path: Path, tiny_checkpoint: Path) -> None:  # noqa: F811
    bag = dataset / ROLLOUT
    initial = read_metadata(bag)["custom_data"]
    states = tmp_path / "states.jsonl"
    labeler = _background(LABELER, str(bag), str(states))
    try:
        while not states.exists() or len(states.read_text().splitlines()) < 3:
            time.sleep(0.01)
        reads = []
        for _ in range(10):  # reading while the label flips: never torn, never skipped
            episodes, bad = load_episodes(dataset, [ROLLOUT])
            assert bad == [], bad
            custom = next(e for e in episodes if e.episode_id == ROLLOUT).custom_data
            reads.append([custom[F.KEY_LABEL], facts_digest(custom)])
        outcome = curate(dataset, "athena", 0.5, tiny_checkpoint,
                         small_config(tmp_path / "features"))
    finally:
        labeler.kill()
        labeler.wait()
    written = [json.loads(line) for line in states.read_text().splitlines() if line]
    known = {tuple(s) for s in written} | {(initial[F.KEY_LABEL], facts_digest(initial))}
    assert len(written) > 10  # the labeler wrote throughout
    assert {tuple(r) for r in reads} <= known
    assert len({tuple(r) for r in reads}) > 1  # the reads did see the label change
    assert not any(ROLLOUT in s for s in outcome.skipped), outcome.skipped
    state = outcome.labels[ROLLOUT]
    assert (state["label"], state["facts_digest"]) in known
    assert state["source"] == F.SOURCE_AUTO
    assert set(outcome.labels) == {f"rollout-{t}-{i:04d}" for t in B.TASKS for i in range(2)}
