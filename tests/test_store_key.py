"""Every array and fact a curation reads is part of the feature store's key.

One episode id is recorded again with exactly one thing changed (positions, velocities,
actions, object pose, each camera, task, kind, label): its ``content_digest`` and its store
entry change, and featurization computes it again instead of reusing stale features. A policy
with two cameras and the object pose observes all of it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from athena_ros.episodes import facts as F
from athena_ros.episodes import write_episode
from athena_ros.episodes.labels import set_label
from athena_ros.episodes.observation import ObservationSpec
from athena_ros.episodes.reader import read_episode
from athena_ros.influence.config import FeaturizeConfig, ProjectionConfig
from athena_ros.influence.featurize import KroneckerFeaturizer, featurize_episodes
from athena_ros.influence.store import FeatureStore, episode_versions
from athena_ros.policy.adapter import FlowMatchingAdapter
from athena_ros.policy.model import FlowMatchingPolicy
from tests import bad_datasets as B
from tests.policy_helpers import tiny_config

SPEC = ObservationSpec(cameras=("cam_high", "cam_left_wrist"), image_size=(8, 10))
EID = "rollout-lift_left-0000"


def _arrays() -> dict:
    a = B.arrays(3)
    rng = np.random.default_rng(3)
    a["images"] = {c: rng.integers(0, 255, (B.T + 1, 8, 10, 3), dtype=np.uint8)
                   for c in SPEC.cameras}
    return a


def _changed(name: str, a: dict) -> dict:
    """``a`` with one array changed by one value (or one camera's one pixel)."""
    a = {**a, "images": dict(a["images"])}
    key, cam = (name.split(":") + [None])[:2]
    arr = (a["images"][cam] if cam else a[key]).copy()
    arr[5, 0] = arr[5, 0] + (1 if cam else 0.01)
    if cam:
        a["images"][cam] = arr
    else:
        a[key] = arr
    return a


def _record(root: Path, name: str, a: dict, task: str = B.TASKS[0],
            kind: str = F.KIND_ROLLOUT, success: bool | None = True) -> Path:
    return write_episode(root / name, "ds", EID, kind=kind, task=task, success=success,
                         timestamps_ns=B.stamps(), **a)


@pytest.fixture(scope="module")
def variants(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("key")
    a = _arrays()
    out = {"base": _record(root, "base", a)}
    for name in ("qpos", "qvel", "actions", "object_pose", "images:cam_high",
                 "images:cam_left_wrist"):
        out[name] = _record(root, name.replace(":", "_"), _changed(name, a))
    out["task"] = _record(root, "task", a, task=B.TASKS[1])
    out["kind"] = _record(root, "kind", a, kind=F.KIND_DEMO, success=None)
    out["label"] = _record(root, "label", a)
    set_label(out["label"], False, F.SOURCE_OPERATOR)
    return out


def test_each_change_alone_changes_the_digest_and_the_entry_and_is_featurized_again(
        variants: dict[str, Path], tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = FlowMatchingPolicy(tiny_config(observation=SPEC, image_features=4))
    adapter = FlowMatchingAdapter(model)
    featurizer = KroneckerFeaturizer(model, ProjectionConfig(k_in=2, k_out=2))
    cfg = FeaturizeConfig(num_draws=1)
    episodes = {name: read_episode(path, spec=SPEC) for name, path in variants.items()}
    assert {e.episode_id for e in episodes.values()} == {EID}
    digests = {name: e.content_digest for name, e in episodes.items()}
    assert len(set(digests.values())) == len(digests), digests  # each change is seen

    def featurize(name: str) -> tuple[list[str], Path]:
        source = {EID: episodes[name]}
        store = FeatureStore(tmp_path, "ckpt", "training_loss", featurizer.cfg,
                             cfg, featurizer.feature_dim, episode_versions(source))
        done: list[str] = []
        featurize_episodes(adapter, source, "training_loss", store, featurizer, cfg,
                           featurized=done)
        return done, store._file(EID, ".npy")

    assert featurize("base")[0] == [EID]
    assert featurize("base")[0] == []  # unchanged: reused
    entries = {}
    for name in variants:
        if name != "base":
            done, entries[name] = featurize(name)
            assert done == [EID], f"{name} changed but its stale features were reused"
    assert len(set(entries.values()) | {featurize("base")[1]}) == len(variants)
    base_rows = np.load(featurize("base")[1])
    for name in ("qpos", "qvel", "actions", "object_pose", "images:cam_high",
                 "images:cam_left_wrist", "task"):
        assert not np.array_equal(np.load(entries[name]), base_rows), name  # the model reads it


def test_relabeling_changes_only_the_label_facts(variants: dict[str, Path]) -> None:
    base, label = (read_episode(variants[n], spec=SPEC) for n in ("base", "label"))
    assert (base.label, label.label) == (F.LABEL_SUCCESS, F.LABEL_FAILURE)
    same = dataclasses.replace(label, custom_data=base.custom_data)
    assert same.content_digest == base.content_digest
