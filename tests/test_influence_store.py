"""Feature store: resume after an interruption, invalidation on a changed checkpoint, blocks."""

from __future__ import annotations

import errno
import shutil

import numpy as np
import pytest
import torch
from test_influence_adapters import make_setup

from athena_ros.atomic import write_atomic
from athena_ros.influence.config import FeaturizeConfig, ProjectionConfig, StoreConfig
from athena_ros.influence.featurize import KroneckerFeaturizer, featurize_episodes
from athena_ros.influence.store import FeatureStore, StoreFullError, _Writes, checkpoint_hash

PROJ = ProjectionConfig(k_in=3, k_out=2, seed=4)
FEAT = FeaturizeConfig(num_draws=2, batch_size=2, seed=3, dtype="float64")


class _Crash(RuntimeError):
    pass


class _CrashingAdapter:
    """Delegates to an adapter and raises on the n-th collate call (a simulated kill)."""

    def __init__(self, inner, crash_at: int) -> None:
        self.inner, self.calls, self.crash_at = inner, 0, crash_at
        self.model, self.noise_shape = inner.model, inner.noise_shape

    def episode_samples(self, ep):
        return self.inner.episode_samples(ep)

    def collate(self, samples):
        self.calls += 1
        if self.calls == self.crash_at:
            raise _Crash("killed")
        return self.inner.collate(samples)

    def training_loss(self, *a):
        return self.inner.training_loss(*a)

    def test_quantity(self, *a):
        return self.inner.test_quantity(*a)


def _store(root, model, feat):
    return FeatureStore(root, checkpoint_hash(model), "training_loss", PROJ, FEAT,
                        feat.feature_dim)


def test_interrupted_run_resumes_with_identical_results(tmp_path):
    adapter, episodes = make_setup("seq")
    feat = KroneckerFeaturizer(adapter.model, PROJ)
    ref = _store(tmp_path / "ref", adapter.model, feat)
    featurize_episodes(adapter, episodes, "training_loss", ref, feat, FEAT)

    store = _store(tmp_path / "run", adapter.model, feat)
    crashing = _CrashingAdapter(adapter, crash_at=4)  # ep0: 2 batches, ep1: 2 batches
    with pytest.raises(_Crash):
        featurize_episodes(crashing, episodes, "training_loss", store, feat, FEAT)
    assert store.episode_ids() == ["ep0"]
    counting = _CrashingAdapter(adapter, crash_at=-1)
    ids = featurize_episodes(counting, episodes, "training_loss", store, feat, FEAT)
    assert ids == ["ep0", "ep1", "ep2"] and store.episode_ids() == ids
    assert counting.calls == 2 + 3  # ep1 (4 samples) and ep2 (5 samples) only
    for eid in ids:
        assert np.array_equal(store.rows(eid), ref.rows(eid))
        assert store.sample_ids(eid) == ref.sample_ids(eid)


def test_changed_checkpoint_invalidates(tmp_path):
    adapter, episodes = make_setup("mlp")
    feat = KroneckerFeaturizer(adapter.model, PROJ)
    old = _store(tmp_path, adapter.model, feat)
    featurize_episodes(adapter, episodes, "training_loss", old, feat, FEAT)
    with torch.no_grad():
        adapter.model.fc1.weight.add_(0.1)
    new = _store(tmp_path, adapter.model, feat)
    assert new.path != old.path and new.episode_ids() == []
    featurize_episodes(adapter, episodes, "training_loss", new, feat, FEAT)
    assert not np.allclose(new.rows("ep0"), old.rows("ep0"))
    reopened = _store(tmp_path, adapter.model, feat)
    assert reopened.path == new.path and reopened.episode_ids() == ["ep0", "ep1", "ep2"]


def test_row_blocks_and_summed_features(tmp_path):
    adapter, episodes = make_setup("mlp")
    feat = KroneckerFeaturizer(adapter.model, PROJ)
    store = _store(tmp_path, adapter.model, feat)
    ids = featurize_episodes(adapter, episodes, "training_loss", store, feat, FEAT)
    blocks = list(store.iter_blocks(ids, block_rows=5))
    assert [b.shape[0] for b in blocks] == [5, 5, 2]  # 3 + 4 + 5 rows
    np.testing.assert_array_equal(np.concatenate(blocks),
                                  np.concatenate([store.rows(e) for e in ids]))
    np.testing.assert_allclose(store.summed(ids)[1], store.rows("ep1").sum(axis=0))
    assert store.num_rows(ids) == 12


def test_non_finite_rows_are_rejected_with_the_episode(tmp_path):
    store = FeatureStore(tmp_path, "abc", "training_loss", PROJ, FEAT, 4)
    rows = np.ones((2, 4))
    rows[1, 2] = np.nan
    with pytest.raises(FloatingPointError, match="episode 'bad'"):
        store.put("bad", ["bad:0", "bad:1"], rows)
    with pytest.raises(ValueError, match="expected"):
        store.put("short", ["s:0"], np.ones((1, 3)))
    with pytest.raises(KeyError, match="not in feature store"):
        store.rows("missing")


def test_a_full_disk_under_a_large_entry_is_named_full(tmpfs):
    # the budget refuses an entry the disk cannot hold before writing it, naming the store
    store = FeatureStore(tmpfs, "abc", "training_loss", PROJ, FEAT, 1000,
                         config=StoreConfig(min_free_mb=0))
    store.put("small", ["small:0"], np.ones((1, 1000)))
    (tmpfs / "filler").write_bytes(b"\0" * (shutil.disk_usage(tmpfs).free - 100_000))
    with pytest.raises(StoreFullError,
                       match="no space left on the device .* for episode 'big'.*0.1 MB free"):
        store.put("big", [f"big:{i}" for i in range(50)], np.ones((50, 1000)))  # 400 kB
    assert store.rows("small").shape == (1, 1000)  # complete entries are kept
    assert not store.has("big") and not list(store.path.glob(".*.tmp"))
    # a disk filled by another writer after that check: numpy writes a large array to a real
    # file directly, and a short write without an errno must still come back as ENOSPC
    with pytest.raises(OSError) as info:
        write_atomic(tmpfs / "big.npy", lambda fh: np.save(_Writes(fh), np.ones((50, 1000))))
    assert info.value.errno == errno.ENOSPC and not list(tmpfs.glob(".*.tmp"))


def test_the_float16_form_halves_the_bytes_and_reads_back_close(tmp_path):
    feat32 = FeaturizeConfig(num_draws=2, batch_size=2, seed=3, dtype="float32")
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(30, 400)).astype(np.float32)
    rows[0, :5] = [2.0**18, -2e5, 1e-3, 0.0, 7.0]  # past float16's 65504, and small beside it
    stores = {form: FeatureStore(tmp_path, "abc", "training_loss", PROJ, feat32, 400,
                                 config=StoreConfig(form=form)) for form in ("plain", "float16")}
    for store in stores.values():
        store.put("ep", [f"ep:{i}" for i in range(30)], rows)
    plain, half = stores["plain"], stores["float16"]
    assert plain.path != half.path  # the form is part of the key
    np.testing.assert_array_equal(plain.rows("ep"), rows)
    back = half.rows("ep")
    assert back.dtype == np.float32 and np.isfinite(back).all()
    # float16 keeps 11 significant bits of each value once scaled to the entry's largest
    np.testing.assert_allclose(back, rows, rtol=2**-11, atol=2.0**18 * 2**-24)
    assert back[0, 0] == 2.0**18 and back[0, 3] == 0.0  # a power of two, zero: exact
    size = {f: s._file("ep", ".npy").stat().st_size for f, s in stores.items()}
    assert size["float16"] < 0.51 * size["plain"]
    reopened = FeatureStore(tmp_path, "abc", "training_loss", PROJ, feat32, 400,
                            config=StoreConfig(form="float16"))
    np.testing.assert_array_equal(reopened.rows("ep"), back)
    np.testing.assert_allclose(reopened.summed(["ep"])[0], rows.sum(axis=0, dtype=np.float64),
                               rtol=1e-3, atol=1.0)
    with pytest.raises(ValueError, match="store.form must be one of"):
        FeatureStore(tmp_path, "abc", "training_loss", PROJ, feat32, 400,
                     config=StoreConfig(form="int8"))
