"""``athena-ros cache du|prune`` over a real feature store: listing, and removal by age, down
to a size, or all, never of a key a live store holds open."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from athena_ros.cli import main as cli
from athena_ros.influence.config import FeaturizeConfig, ProjectionConfig, StoreConfig
from athena_ros.influence.store import FeatureStore
from athena_ros.influence.store_budget import keys, usage

PROJ = ProjectionConfig(k_in=2, k_out=2)
FEAT = FeaturizeConfig(num_draws=1, dtype="float64")
DIM = 500
DAY = 86400.0


def _key(root: Path, name: str, age_days: float, episodes: int = 2) -> FeatureStore:
    store = FeatureStore(root, name, "training_loss", PROJ, FEAT, DIM,
                         config=StoreConfig(min_free_mb=0))
    for e in range(episodes):
        store.put(f"{name}{e}", [f"{name}{e}:{i}" for i in range(20)], np.ones((20, DIM)))
    store.close()
    t = time.time() - age_days * DAY
    os.utime(store.path / "used", (t, t))
    return store


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    root = tmp_path / "ds_report" / "features"
    for name, age in (("month", 30), ("week", 7), ("today", 0)):
        _key(root, name, age)
    return root


def _names(root: Path) -> list[str]:
    return [k.key["checkpoint"] for k in keys(root)]


def test_du_lists_keys_least_recently_used_first(root: Path, capsys) -> None:
    assert cli(["cache", "du", str(root)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"feature store {root}: 3 key(s), ")
    rows = out[2:]
    assert [r.split()[-1] for r in rows] == ["month", "week", "today"]
    assert rows[0].split()[0] == keys(root)[0].digest and "30d ago" in rows[0]
    assert all("training_loss" in r and "float64" in r and " 2 " in r for r in rows)
    # --bags finds the dataset's default store
    assert cli(["cache", "du", "--bags", str(root.parents[1] / "ds")]) == 0
    assert "3 key(s)" in capsys.readouterr().out


def test_prune_by_age_to_a_size_and_all(root: Path, capsys) -> None:
    assert cli(["cache", "prune", str(root), "--older-than", "10d", "--dry-run"]) == 0
    assert "would remove" in capsys.readouterr().out and len(_names(root)) == 3
    assert cli(["cache", "prune", str(root), "--older-than", "10d"]) == 0
    assert _names(root) == ["week", "today"]
    per_key = usage(root) / 2
    assert cli(["cache", "prune", str(root), "--to-gb", str(1.5 * per_key / 1e9)]) == 0
    assert _names(root) == ["today"] and usage(root) <= 1.5 * per_key
    held = FeatureStore(root, "today", "training_loss", PROJ, FEAT, DIM,
                        config=StoreConfig(min_free_mb=0))
    _key(root, "other", 1)
    capsys.readouterr()
    assert cli(["cache", "prune", str(root), "--all"]) == 0
    assert "a running curation has it open" in capsys.readouterr().out
    assert _names(root) == ["today"] and held.has("today0")  # open: kept, intact
    held.close()
    assert cli(["cache", "prune", str(root), "--all"]) == 0
    assert _names(root) == [] and not [p for p in root.iterdir() if p.is_dir()]


def test_prune_asks_what_and_reads_ages(root: Path, capsys) -> None:
    assert cli(["cache", "prune", str(root)]) == 1
    assert "--all, --older-than AGE or --to-gb GB" in capsys.readouterr().out
    assert cli(["cache", "du", str(root / "missing")]) == 1
    assert cli(["cache", "prune", str(root), "--older-than", "a week"]) == 1
    assert "e.g. 7d" in capsys.readouterr().out and len(_names(root)) == 3
    assert cli(["cache", "prune", str(root), "--older-than", "0.5w"]) == 0  # 3.5 days
    assert _names(root) == ["today"]
