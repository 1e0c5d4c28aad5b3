"""Featurization + RTA + scores over 2 gloo ranks equal one process's.

Both runs are separate processes started the same way (torch.multiprocessing spawn, one torch
thread), so only the number of ranks differs; ranks meet on tcp://127.0.0.1:<free port>.
"""

from __future__ import annotations

import logging
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from test_influence_adapters import make_episode, make_setup

from athena_ros.influence.config import (
    FeaturizeConfig,
    HessianConfig,
    InfluenceConfig,
    MIIConfig,
    ProjectionConfig,
    StoreConfig,
)
from athena_ros.influence.distributed import LOCAL, TorchReducer, resolve_device, shard
from athena_ros.influence.rta import array_blocks, fit_dense, fit_rta

OBS, H, A = 3, 4, 2


def _data():
    adapter, _ = make_setup("seq", dtype=torch.float32)
    demos = {f"demo{i:02d}": make_episode(f"demo{i:02d}", 3 + i % 4, OBS, H, A, 50 + i,
                                          torch.float32) for i in range(9)}
    rollouts = {f"ro{j}": make_episode(f"ro{j}", 4 + j, OBS, H, A, 90 + j, torch.float32)
                for j in range(4)}
    demo_tasks = {e: "AB"[i % 2] for i, e in enumerate(sorted(demos))}
    rollout_tasks = {e: "AB"[j % 2] for j, e in enumerate(sorted(rollouts))}
    returns = {"ro0": 1, "ro1": -1, "ro2": -1, "ro3": 1}
    return adapter, demos, rollouts, demo_tasks, rollout_tasks, returns


#: name -> (Hessian method, product dtype, tolerance of S relative to max |S|): float32
#: products summed in another order (other row blocks per rank) differ in the last bits.
METHODS = {"rta32": ("rta", "float32", 1e-4), "rta64": ("rta", "float64", 1e-9),
           "dense": ("dense", "float64", 1e-9)}


def _cfg(root: Path, name: str) -> InfluenceConfig:
    method, dtype, _ = METHODS[name]
    return InfluenceConfig(
        projection=ProjectionConfig(k_in=3, k_out=3),
        featurize=FeaturizeConfig(num_draws=2, batch_size=3, dtype="float32"),
        store=StoreConfig(root=str(root), block_rows=5),
        hessian=HessianConfig(method=method, rank=12, oversampling=4, power_iters=1, dtype=dtype),
        mii=MIIConfig(method="mii"),
    )


def _worker(rank: int, world: int, port: int, root: str, out: str) -> None:
    from athena_ros.curation.select import select
    from athena_ros.influence.pipeline import compute_influence

    torch.set_num_threads(1)
    reducer = LOCAL
    if world > 1:
        torch.distributed.init_process_group(
            "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
        reducer = TorchReducer()
    adapter, demos, rollouts, demo_tasks, rollout_tasks, returns = _data()
    done: list[int] = []  # episodes each featurize_episodes call computed (the rest are shards
    handler = logging.Handler()  # of other ranks, or already in the store)
    handler.emit = lambda rec: done.append(rec.args[0]) if rec.msg.startswith("featurized") else 0
    logging.getLogger("athena_ros.influence.featurize").addHandler(handler)
    logging.getLogger("athena_ros.influence.featurize").setLevel(logging.INFO)
    saved = {}
    for method in METHODS:
        res = compute_influence(adapter, demos, rollouts, demo_tasks, rollout_tasks, returns,
                                _cfg(Path(root), method), checkpoint="ckpt", reducer=reducer)
        kept = select(res.demo_ids, res.scores.score, [demo_tasks[e] for e in res.demo_ids],
                      0.34).kept
        saved.update({f"{method}_s": res.s, f"{method}_score": res.scores.score,
                      f"{method}_kept": np.array(sorted(kept))})
    saved["demo_ids"] = np.array(res.demo_ids)
    saved["featurized"] = np.array(done)
    np.savez(f"{out}_rank{rank}.npz", **saved)
    if world > 1:
        torch.distributed.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(world: int, root: Path, out: Path) -> list[dict[str, np.ndarray]]:
    mp.spawn(_worker, args=(world, _free_port(), str(root), str(out)), nprocs=world, join=True)
    return [dict(np.load(f"{out}_rank{r}.npz")) for r in range(world)]


def _store_rows(root: Path) -> dict[str, np.ndarray]:
    return {str(p.relative_to(root)): np.load(p) for p in sorted(root.rglob("*.npy"))}


def test_two_gloo_ranks_equal_one_process(tmp_path):
    one = _run(1, tmp_path / "one", tmp_path / "one")[0]
    two = _run(2, tmp_path / "two", tmp_path / "two")
    rows1, rows2 = _store_rows(tmp_path / "one"), _store_rows(tmp_path / "two")
    assert rows1 and rows1.keys() == rows2.keys()  # same store keys and episode files
    for key, r in rows1.items():
        assert np.array_equal(r, rows2[key]), key  # bitwise-equal features
    for rank in two:  # every rank holds the same result
        np.testing.assert_array_equal(rank["demo_ids"], one["demo_ids"])
        for method, (_, _, tol) in METHODS.items():
            s1 = one[f"{method}_s"]
            np.testing.assert_allclose(rank[f"{method}_s"], s1, rtol=0, atol=tol * abs(s1).max())
            np.testing.assert_array_equal(rank[f"{method}_kept"], one[f"{method}_kept"])
        np.testing.assert_array_equal(two[0]["rta32_s"], rank["rta32_s"])  # ranks agree bitwise
    assert 0 < len(one["rta32_kept"]) < len(one["demo_ids"])
    # one process computes all 9 demos and 4 rollouts once (then reuses the store); rank 0 of 2
    # computes demo00, 02, .., 08 and ro0, ro2; rank 1 the others
    np.testing.assert_array_equal(one["featurized"], [9, 4, 0, 0, 0, 0])
    np.testing.assert_array_equal(two[0]["featurized"], [5, 2, 0, 0, 0, 0])
    np.testing.assert_array_equal(two[1]["featurized"], [4, 2, 0, 0, 0, 0])


def test_shards_are_deterministic_round_robin_over_sorted_ids():
    ids = ["c", "a", "e", "b", "d"]
    assert shard(ids, 0, 2) == ["a", "c", "e"] and shard(ids, 1, 2) == ["b", "d"]
    assert sorted(shard(ids, 0, 3) + shard(ids, 1, 3) + shard(ids, 2, 3)) == sorted(ids)
    assert shard(ids, 0, 1) == sorted(ids)


def test_device_products_equal_host_products():
    """The torch path of the Hessian products (what runs on a GPU), here on the CPU device."""
    rng = np.random.default_rng(3)
    g = (rng.standard_normal((300, 40)) * np.exp(-np.arange(40) / 6)).astype(np.float32)
    te, tr = rng.standard_normal((4, 40)), g[:25].astype(np.float64)
    cpu = torch.device("cpu")
    for fit in (fit_rta, fit_dense):
        cfg = HessianConfig(rank=10, oversampling=5, power_iters=1, complement=True)
        host = fit(array_blocks(g, 64), cfg)
        dev = fit(array_blocks(g, 64), cfg, device=cpu)
        np.testing.assert_allclose(dev.score(te, tr, cpu), host.score(te, tr), rtol=1e-5)
        assert dev.damping == pytest.approx(host.damping, rel=1e-6)
        bad = g.copy()
        bad[117, 3] = np.nan
        with pytest.raises(FloatingPointError, match="row 117"):
            fit(array_blocks(bad, 64), cfg, device=cpu)


def test_cuda_asked_without_a_gpu_is_a_clear_error():
    if torch.cuda.is_available():
        assert resolve_device("cuda").type == "cuda"
        return
    with pytest.raises(ValueError, match="sees no CUDA device"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        resolve_device("tpu")
    assert resolve_device("cpu") == torch.device("cpu")
