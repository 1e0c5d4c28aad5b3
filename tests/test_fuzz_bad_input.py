"""Fuzzing curation with a deterministic generator of bad datasets.

Each case is a dataset of good bags plus one bad entry: the named cases of
``tests/bad_datasets.py`` and random mutations (fixed seeds) of one bag's metadata.yaml or MCAP
bytes. For every case: no crash, every good demo curated, the bad entry skipped with a reason
naming it (or, for a mutation that happens to leave a valid bag, curated), and the input
tree byte-identical afterwards. ``tss`` curates every case, ``athena`` a few.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from athena_ros.curation.job import CurationError, curate
from tests import bad_datasets as B
from tests.test_bad_input import small_config, tiny_checkpoint  # noqa: F401 (fixture)

BAD = "demo-bad"


def mutate_metadata(root: Path, seed: int) -> None:
    """One bag whose metadata.yaml has random bytes, lines or values changed."""
    rng = np.random.default_rng(seed)
    meta = B.demo(root, BAD, B.TASKS[0], 99) / "metadata.yaml"
    how = seed % 4
    if how == 0:  # a fact replaced by a value of another type or an unknown one
        doc = yaml.safe_load(meta.read_text())
        custom = doc["rosbag2_bagfile_information"]["custom_data"]
        key = sorted(custom)[int(rng.integers(len(custom)))]
        custom[key] = [None, 3, [1, 2], {"a": 1}, "teleop", "maybe", "-1"][int(rng.integers(7))]
        meta.write_text(yaml.safe_dump(doc, sort_keys=False))
        return
    data = bytearray(meta.read_bytes())
    if how == 1:  # flipped bytes
        for pos in rng.integers(0, len(data), size=int(rng.integers(1, 12))):
            data[pos] = int(rng.integers(0, 256))
    elif how == 2:  # lines deleted
        lines = data.split(b"\n")
        for _ in range(int(rng.integers(1, 6))):
            del lines[int(rng.integers(len(lines)))]
        data = bytearray(b"\n".join(lines))
    else:  # cut short
        data = data[: int(rng.integers(0, len(data)))]
    meta.write_bytes(bytes(data))


def mutate_mcap(root: Path, seed: int) -> None:
    """One bag whose MCAP file has random bytes flipped, a range zeroed, or is cut short."""
    rng = np.random.default_rng(1000 + seed)
    (mcap,) = B.demo(root, BAD, B.TASKS[0], 99).glob("*.mcap")
    data = bytearray(mcap.read_bytes())
    how = seed % 3
    if how == 0:
        for pos in rng.integers(0, len(data), size=int(rng.integers(1, 40))):
            data[pos] ^= int(rng.integers(1, 256))
    elif how == 1:
        start = int(rng.integers(0, len(data)))
        data[start : start + int(rng.integers(8, 512))] = bytes(
            len(data[start : start + int(rng.integers(8, 512))]))
    else:
        data = data[: int(rng.integers(8, len(data)))]
    mcap.write_bytes(bytes(data))


CASES = (
    [(f"named: {name}", builder, reason) for name, (builder, reason) in sorted(B.SKIPPED.items())]
    + [(f"metadata mutation {s}", lambda r, s=s: mutate_metadata(r, s), None) for s in range(10)]
    + [(f"mcap mutation {s}", lambda r, s=s: mutate_mcap(r, s), None) for s in range(12)]
)
ATHENA_CASES = {"named: NaN in a labeled rollout", "named: swapped stamps",
                "metadata mutation 0", "mcap mutation 0"}


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fuzz_good") / "ds"
    B.good_dataset(root, demos_per_task=2, rollouts_per_task=2)
    return root


@pytest.fixture(scope="module")
def outcomes() -> dict[str, str]:
    """What happened to each mutation's bad entry: skipped or curated."""
    return {}


@pytest.mark.parametrize("name,builder,reason", CASES, ids=[c[0] for c in CASES])
def test_fuzz_case(name: str, builder, reason: str | None, good: Path, tmp_path: Path,
                   tiny_checkpoint: Path, outcomes: dict[str, str]) -> None:  # noqa: F811
    ds = tmp_path / "bags" / "ds"
    shutil.copytree(good, ds)
    builder(ds)
    bad_dir = next(p for p in ds.iterdir() if p.name.endswith("-bad"))
    before = B.tree_digest(ds)
    good_demos = sorted(p.name for p in good.iterdir() if p.name.startswith("demo-"))
    methods = ["tss", "athena"] if name in ATHENA_CASES else ["tss"]
    for method in methods:
        outcome = curate(ds, method, 0.5, tiny_checkpoint, small_config(tmp_path / "f"))
        curated = sorted(d.episode_id for d in outcome.demos)
        named = [s for s in outcome.skipped if str(bad_dir) in s]
        if reason is not None:
            assert curated == good_demos
            assert any(re.search(reason, s) for s in named), outcome.skipped
        elif named:  # a mutation the reader refused
            assert curated == good_demos
            outcomes[name] = "skipped"
        else:  # a mutation that left a valid bag
            assert curated == sorted([*good_demos, BAD])
            outcomes[name] = "curated"
        assert all(s.strip() for s in outcome.skipped)
    assert B.tree_digest(ds) == before


def test_fuzz_mutations_mostly_hit(outcomes: dict[str, str]) -> None:
    """The random mutations exercise the refusals: most of them are skipped, none crashed."""
    if not outcomes:
        pytest.skip("run with the fuzz cases (they record what each mutation did)")
    assert sum(v == "skipped" for v in outcomes.values()) >= len(outcomes) // 2, outcomes


@pytest.mark.parametrize("name", sorted(B.REFUSED))
def test_fuzz_refused_datasets(name: str, good: Path, tmp_path: Path) -> None:
    builder, reason = B.REFUSED[name]
    ds = tmp_path / "bags" / "ds"
    shutil.copytree(good, ds)
    builder(ds)
    before = B.tree_digest(ds)
    with pytest.raises(CurationError, match=reason):
        curate(ds, "tss", 0.5)
    assert B.tree_digest(ds) == before
