"""The feature store's budget: store.max_gb with LRU eviction of whole keys, never exceeded
(not even mid-write); the recorder's reserve kept free while it records; a kill mid-eviction.

Sizes are real: entries of float64 rows on the disk, measured with ``disk_bytes`` and, for
the reserve, with the free space of a real (tmpfs) disk that the recorder writes to as well.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from athena_ros.atomic import KILL_ENV
from athena_ros.episodes.writer import EpisodeWriter
from athena_ros.influence.config import FeaturizeConfig, ProjectionConfig, StoreConfig
from athena_ros.influence.store import FeatureStore, StoreFullError
from athena_ros.influence.store_budget import (
    EVICTING,
    MIN_FREE_MB,
    StoreBudget,
    keys,
    recorder_min_free_mb,
    usage,
)

REPO = Path(__file__).resolve().parents[1]
PROJ = ProjectionConfig(k_in=3, k_out=2, seed=4)
FEAT = FeaturizeConfig(num_draws=1, batch_size=2, seed=3, dtype="float64")
DIM = 1000
ROWS = 10  # an entry: 10 x 1000 float64, 80 kB (+ its sidecar)


def _store(root: Path, name: str, max_mb: float | None = None, free_mb: float = 0.0,
           form: str = "plain") -> FeatureStore:
    cfg = StoreConfig(max_gb=None if max_mb is None else max_mb / 1e3, min_free_mb=free_mb,
                      form=form)
    return FeatureStore(root, name, "training_loss", PROJ, FEAT, DIM, config=cfg)


def _rows(seed: int, n: int = ROWS) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, DIM))


def _fill(root: Path, name: str, episodes: int, age_s: float, **kw) -> Path:
    """A closed key ``name`` with ``episodes`` entries, last used ``age_s`` seconds ago."""
    with _store(root, name, **kw) as store:
        for e in range(episodes):
            store.put(f"{name}-ep{e}", [f"{name}-ep{e}:{i}" for i in range(ROWS)], _rows(e))
    t = os.path.getmtime(store.path / "used") - age_s
    os.utime(store.path / "used", (t, t))
    return store.path


def _state(root: Path) -> dict[str, dict[str, bytes]]:
    """Every file of the root but the empty marks and locks, by key, with its bytes."""
    out: dict[str, dict[str, bytes]] = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.suffix != ".lock" and p.name != "used":
            out.setdefault(p.parent.name, {})[p.name] = p.read_bytes()
    return out


def test_least_recently_used_keys_are_evicted_whole_to_stay_under_max_gb(tmp_path: Path):
    root = tmp_path / "features"
    old, mid = _fill(root, "old", 3, age_s=300), _fill(root, "mid", 3, age_s=100)
    key_mb = usage(root) / 2 / 1e6
    store = _store(root, "new", max_mb=2.5 * key_mb)
    for e in range(3):  # the third entry does not fit beside old and mid: old goes, whole
        store.put(f"new-ep{e}", [f"n{e}:{i}" for i in range(ROWS)], _rows(10 + e))
        assert usage(root) <= store.budget.max_bytes
    assert not old.exists() and mid.exists() and not list(root.glob(EVICTING + "*"))
    assert [k.digest for k in keys(root)] == [mid.name, store.path.name]  # LRU first
    assert all(_store(root, "mid").has(f"mid-ep{e}") for e in range(3))  # intact, unevicted
    # a key open in a live process is never evicted, however old: with mid held, the store
    # cannot make room and says why, writing nothing
    held = _store(root, "mid")
    os.utime(held.path / "used", (0, 0))
    big = _rows(0, n=int(0.8 * key_mb * 1e6 / 8 / DIM))
    with pytest.raises(StoreFullError,
                       match="no room within store.max_gb for episode 'big'.*in use"):
        store.put("big", [f"b:{i}" for i in range(len(big))], big)
    assert not store.has("big") and held.has("mid-ep0")
    held.close()
    with pytest.raises(StoreFullError, match="more than store.max_gb"):  # never fits whole
        store.put("huge", [f"h:{i}" for i in range(4 * len(big))], np.vstack([big] * 4))


_WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from pathlib import Path
    from athena_ros.influence.config import FeaturizeConfig, ProjectionConfig, StoreConfig
    from athena_ros.influence.store import FeatureStore
    root, name, max_mb, n = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
    cfg = StoreConfig(max_gb=max_mb / 1e3, min_free_mb=0.0)
    store = FeatureStore(root, name, "training_loss", ProjectionConfig(k_in=3, k_out=2, seed=4),
                         FeaturizeConfig(num_draws=1, batch_size=2, seed=3, dtype="float64"),
                         1000, config=cfg)
    for e in range(n):
        rows = np.random.default_rng(100 + e).normal(size=(10, 1000))
        store.put(f"{name}-ep{e}", [f"{name}-ep{e}:{i}" for i in range(10)], rows)
""")


def _write(root: Path, name: str, max_mb: float, n: int, kill_at: str | None = None
           ) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != KILL_ENV}
    if kill_at:
        env[KILL_ENV] = kill_at
    return subprocess.Popen([sys.executable, "-c", _WRITER, str(root), name, str(max_mb),
                             str(n)], env=env, cwd=REPO)


def test_max_gb_holds_while_the_entry_is_written(tmp_path: Path):
    # killed at the moment each temporary is complete and not yet renamed (the peak of a
    # write: the old files, the evicted key's leftovers and the new bytes all on the disk)
    template = tmp_path / "template"
    _fill(template, "old", 3, age_s=300)
    _fill(template, "mid", 3, age_s=100)
    max_mb = 2.5 * usage(template) / 2 / 1e6
    for k in range(1, 7):  # 3 entries x (.npy, .json)
        root = tmp_path / f"k{k}"
        shutil.copytree(template, root)
        assert _write(root, "new", max_mb, 3, kill_at=f"store.{'npy' if k % 2 else 'json'}"
                      f".tmp:{(k + 1) // 2}").wait() == -signal.SIGKILL
        assert list(root.rglob(".*.tmp")), "killed with its temporary on the disk"
        assert usage(root) <= max_mb * 1e6, f"over store.max_gb at write point {k}"


def test_a_kill_mid_eviction_reruns_to_the_uninterrupted_result(tmp_path: Path):
    template = tmp_path / "template"
    for name, age in (("a", 400), ("b", 300), ("c", 200)):
        _fill(template, name, 3, age_s=age)
    max_mb = 2.2 * usage(template) / 3 / 1e6  # "new" needs a and b gone: two evictions
    ref = tmp_path / "reference"
    shutil.copytree(template, ref)
    assert _write(ref, "new", max_mb, 3).wait() == 0
    expected = _state(ref)
    assert len(expected) == 2 and not list(ref.glob(EVICTING + "*"))  # c and new
    # between the renaming and every file of either eviction (a key has 3 x 2 files, a
    # manifest and its marks)
    points = ["store.evict.renamed:1", "store.evict.renamed:2"] + [
        f"store.evict.unlink:{k}" for k in (1, 9, 15)]
    for point in points:
        root = tmp_path / point.replace(":", "_")
        shutil.copytree(template, root)
        assert _write(root, "new", max_mb, 3, kill_at=point).wait() == -signal.SIGKILL, point
        # consistent meanwhile: each old key there is whole (listing it does not use it), or
        # gone under its eviction name
        left = {i.key["checkpoint"]: i.entries for i in keys(root)}
        assert {n: k for n, k in left.items() if n != "new"} in (
            {"a": 3, "b": 3, "c": 3}, {"b": 3, "c": 3}, {"c": 3}), point
        assert _write(root, "new", max_mb, 3).wait() == 0, point
        assert _state(root) == expected, point


def test_two_writers_share_one_root_and_its_budget(tmp_path: Path):
    root = tmp_path / "features"
    for name, age in (("a", 400), ("b", 300)):
        _fill(root, name, 3, age_s=age)
    max_mb = 2.5 * usage(root) / 2 / 1e6  # room for two keys and a half
    procs = [_write(root, name, max_mb, 3) for name in ("x", "y")]
    assert [p.wait() for p in procs] == [0, 0]
    assert sorted(k.key["checkpoint"] for k in keys(root)) == ["x", "y"]
    assert usage(root) <= max_mb * 1e6
    for name in ("x", "y"):
        assert all(_store(root, name).has(f"{name}-ep{e}") for e in range(3))


@pytest.fixture()
def disk(tmpfs_factory) -> Path:
    """A 6 MiB tmpfs, shared by a recording and the store."""
    return tmpfs_factory("disk", "6m")


def _record(bag: EpisodeWriter, step: int, n: int) -> None:
    """``n`` control steps, each with a 20 kB camera frame, written through to the disk."""
    for k in range(step, step + n):
        bag.write_step(k * 20_000_000, np.zeros(14), action=np.zeros(14))
        bag.write_raw("/cam_high", "sensor_msgs/msg/Image", bytes(20_000), k * 20_000_000)
    bag.flush()


def test_the_recorders_reserve_is_kept_free_while_it_records(disk: Path):
    reserve_mb = 2.0
    bag = EpisodeWriter(disk / "bags", "ds", "demo-lift_left-r1", kind="demo",
                        task="lift_left").open()
    old = _fill(disk / "features", "old", 3, age_s=300, free_mb=reserve_mb)
    store = _store(disk / "features", "new", free_mb=reserve_mb)
    evicted_old, stopped = False, None
    for e in range(40):
        _record(bag, 5 * e, 5)  # the recording may take the reserve: it is kept for it
        before = shutil.disk_usage(disk).free
        try:
            store.put(f"new-ep{e}", [f"n{e}:{i}" for i in range(ROWS)], _rows(e))
        except StoreFullError as exc:
            stopped = str(exc)
            assert shutil.disk_usage(disk).free == before  # it wrote nothing
            break
        evicted_old = evicted_old or not old.exists()
        assert shutil.disk_usage(disk).free >= reserve_mb * 1e6, f"entry {e}"
    # short of space the store first evicted the unused key, then stopped, saying why, and
    # left what is free to the recording, which goes on and is saved
    assert evicted_old and stopped and "kept free for recording" in stopped, stopped
    assert not store.has(f"new-ep{e}") and store.has(f"new-ep{e - 1}")
    _record(bag, 1000, 20)
    assert (bag.close() / "metadata.yaml").exists()


def test_the_reserve_is_the_recorders_own(tmp_path: Path, monkeypatch):
    monkeypatch.chdir(REPO)  # the working directory's config/recorder.yaml, as the CLI's
    params = tmp_path / "recorder.yaml"
    params.write_text("recorder:\n  ros__parameters:\n    min_free_mb: 300.0\n")
    assert recorder_min_free_mb(params) == 300.0
    shipped = recorder_min_free_mb(REPO / "config" / "recorder.yaml")
    assert shipped == MIN_FREE_MB  # the recorder node's parameter default: one value
    assert StoreBudget.from_config(StoreConfig()).reserve_bytes == int(shipped * 1e6)
    assert StoreBudget.from_config(StoreConfig(min_free_mb=5)).reserve_bytes == 5_000_000
