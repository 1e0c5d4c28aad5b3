"""Curation inside demos through every door (issue 37): ``athena-ros curate --granularity
segment | weights`` on a small simulated dataset, and the curator's ``Curate`` service with a
granularity. The result lists every demo's stretches with frames and time ranges, rho is the
share of frames (of weight) removed, the per-timestep contributions beside the result sum to
each demo's local and cross influence, and a whole-demo curation is as before."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from athena_ros.cli import build_parser
from athena_ros.cli import main as cli
from athena_ros.curation.request import CurationRequest
from athena_ros.curation.segment import n_removed
from athena_ros.curation.stretches import Timesteps, frame_map
from athena_ros.curation.usable import CurationError
from athena_ros.episodes import facts as F
from athena_ros.episodes.reader import load_episodes
from tests.ros_required import require

SMALL = ("projection: {k_in: 8, k_out: 8}\nfeaturize: {num_draws: 1}\n"
         "hessian: {rank: 8, oversampling: 4}\n")
HORIZON = 20  # the trained policy's chunk (PolicyConfig.horizon): the shortest stretch


@pytest.fixture(scope="module")
def dataset(sim_dataset, tmp_path_factory) -> tuple[Path, Path, Path]:
    """Demos recorded in simulation, a tiny policy, its labeled rollouts, a small config."""
    config = tmp_path_factory.mktemp("segment") / "small.yaml"
    config.write_text(SMALL)
    return (*sim_dataset, config)


def _curate(dataset, out: Path, *flags: str) -> dict:
    bags, ckpt, config = dataset
    assert cli(["curate", "--bags", str(bags), "--checkpoint", str(ckpt), "--config",
                str(config), "--out", str(out), *flags]) == 0
    return json.loads(out.read_text())


def _check_frames(result: dict, bags: Path) -> dict:
    """Every scored demo has its frames, tiling its length, with bag times of its frames."""
    demos = {e.episode_id: e for e in load_episodes(bags)[0] if e.kind == F.KIND_DEMO}
    frames = frame_map(result["frames"])
    assert [f["episode_id"] for f in result["frames"]] == [d["episode_id"]
                                                           for d in result["demos"]]
    for eid, f in frames.items():
        ep = demos[eid]
        assert f.frames == ep.length
        for s in f.stretches:
            assert (s.start_ns, s.end_ns) == (int(ep.timestamps_ns[s.start]),
                                              int(ep.timestamps_ns[s.stop - 1]))
    return frames


def test_curate_segment_removes_rho_of_the_frames_in_stretches(dataset, tmp_path,
                                                               capsys) -> None:
    bags = dataset[0]
    result = _curate(dataset, tmp_path / "seg.json", "--method", "athena", "--ratio", "0.2",
                     "--granularity", "segment")
    printed = capsys.readouterr().out
    assert result["granularity"] == "segment" and result["ratio"] == 0.2
    frames = _check_frames(result, bags)
    total = sum(f.frames for f in frames.values())
    removed = [s for f in frames.values() for s in f.removed()]
    assert sum(s.length for s in removed) == n_removed(total, 0.2)
    assert removed and all(s.length >= HORIZON for f in frames.values() for s in f.stretches)
    assert f"segment: removed {n_removed(total, 0.2)} of {total} frames" in printed
    for d in result["demos"]:  # kept: a stretch of it is kept
        assert d["kept"] == bool(frames[d["episode_id"]].kept())
    # the per-timestep contributions beside the result sum to each demo's local and cross
    assert result["timesteps"] == "curation_athena_timesteps.npz"
    ts = Timesteps.load(tmp_path / result["timesteps"])
    for d in result["demos"]:
        local, cross = ts.of(d["episode_id"])
        assert len(local) == frames[d["episode_id"]].frames
        assert local.sum() == pytest.approx(d["components"]["local"], rel=1e-6, abs=1e-12)
        assert cross.sum() == pytest.approx(d["components"]["cross"], rel=1e-6, abs=1e-12)


def test_curate_weights_and_a_whole_demo_curation_beside_it(dataset, tmp_path) -> None:
    bags = dataset[0]
    result = _curate(dataset, tmp_path / "w.json", "--method", "cupid", "--ratio", "0.3",
                     "--granularity", "weights", "--smooth-frames", "3")
    frames = _check_frames(result, bags)
    w = np.concatenate([f.frame_weights() for f in frames.values()])
    assert ((w >= 0) & (w <= 1)).all() and (1 - w).sum() / len(w) == pytest.approx(0.3, 1e-9)
    assert result["granularity"] == "weights" and (w < 1).any() and (w > 0).any()
    whole = _curate(dataset, tmp_path / "d.json", "--method", "cupid", "--ratio", "0.3")
    assert (whole["granularity"], whole["frames"]) == ("demo", [])
    assert sum(d["kept"] for d in whole["demos"]) == 6 - round(0.3 * 6)
    assert [d["score"] for d in whole["demos"]] == [d["score"] for d in result["demos"]]


def test_only_influence_methods_curate_inside_demos(dataset, tmp_path, capsys) -> None:
    bags, ckpt, _ = dataset
    for method in ("tss", "athena_outlier"):
        code = cli(["curate", "--bags", str(bags), "--checkpoint", str(ckpt), "--method",
                    method, "--granularity", "segment", "--out", str(tmp_path / "x.json")])
        assert code == 1
        assert (f"granularity segment needs per-timestep influence, which method {method} "
                "does not give; use one of athena, global, cupid") in capsys.readouterr().out
    assert not (tmp_path / "x.json").exists()


def test_the_segment_options_survive_every_door() -> None:
    argv = ["curate", "--bags", "/d/ds", "--method", "global", "--granularity", "segment",
            "--smooth-frames", "7", "--min-stretch", "30", "--merge-gap", "12",
            "--weight-ramp", "0.5"]
    req = CurationRequest.from_namespace(build_parser().parse_args(argv))
    assert (req.granularity, req.smooth_frames, req.min_stretch, req.merge_gap,
            req.weight_ramp) == ("segment", 7, 30, 12, 0.5)
    params = req.segment_params()
    assert (params.smooth, params.min_length, params.merge_gap) == (7, 30, 12)
    assert CurationRequest.from_dict(req.to_dict()) == req
    values = {k: v for k, v in req.to_dict().items() if k != "bags"}
    assert CurationRequest.from_parameters(values, "/d/ds") == req
    for bad in ({"method": "random"}, {"smooth_frames": 0}, {"min_stretch": -1},
                {"granularity": "frames"}):
        with pytest.raises(CurationError):
            CurationRequest.from_dict({**req.to_dict(), **bad}).check()


@pytest.mark.ros
@pytest.mark.slow
def test_the_curate_service_takes_a_granularity(dataset, tmp_path) -> None:
    require("rclpy")
    import rclpy
    from athena_msgs.msg import CurationResult
    from athena_msgs.srv import Curate
    from rclpy.executors import SingleThreadedExecutor

    from athena_ros.nodes.common import LATCHED
    from tests.nodes_harness import NodeProcess, call, wait_for
    from tests.rosgraph import ros_context

    bags, ckpt, config = dataset
    curator = NodeProcess("curator", tmp_path, {
        "bag_root": str(bags.parent), "dataset": bags.name, "checkpoint": str(ckpt),
        "influence_config": str(config), "curate_on_start": False, "method": "athena",
        "out": str(tmp_path / "node")})
    results: list[CurationResult] = []
    try:
        with ros_context() as context:
            node = rclpy.create_node("segment_client", context=context)
            node.create_subscription(CurationResult, "/athena/retained_demos", results.append,
                                     LATCHED)
            executor = SingleThreadedExecutor(context=context)
            executor.add_node(node)
            refused = call(node, executor, Curate, "/curator/curate", Curate.Request(
                dataset=bags.name, method="tss", granularity="segment"))
            assert not refused.success and "needs per-timestep influence" in refused.message
            ok = call(node, executor, Curate, "/curator/curate", Curate.Request(
                dataset=bags.name, ratio=0.25, granularity="segment"))
            assert ok.success and "granularity segment" in ok.message, ok.message
            wait_for(executor, lambda: bool(results), "the segment result", 300, [curator])
            executor.shutdown()
    finally:
        curator.stop()
    msg = results[0]
    assert (msg.method, msg.granularity, msg.ratio) == ("athena", "segment", 0.25)
    assert Path(msg.result_file) == tmp_path / "node" / "curation_athena.json"
    result = json.loads(Path(msg.result_file).read_text())
    frames = _check_frames(result, bags)
    total = sum(f.frames for f in frames.values())
    assert sum(s.length for f in frames.values() for s in f.removed()) == n_removed(total, 0.25)
    assert [(d.episode_id, d.kept) for d in msg.demos] == [
        (d["episode_id"], bool(frames[d["episode_id"]].kept())) for d in result["demos"]]


@pytest.mark.slow
def test_torchrun_ranks_give_the_same_per_timestep_influence(dataset, tmp_path,
                                                              monkeypatch) -> None:
    """Each rank computes its shard's demos; the all-reduced contributions, handed back beside
    the ranks' outcome, equal the one-process run's."""
    monkeypatch.chdir(Path(__file__).resolve().parents[1])  # ranks run `-m athena_ros...`
    flags = ("--method", "global", "--ratio", "0.2", "--granularity", "segment")
    one = _curate(dataset, tmp_path / "one" / "r.json", *flags)
    two = _curate(dataset, tmp_path / "two" / "r.json", *flags, "--launcher", "torchrun",
                  "--nproc", "2")
    a, b = (Timesteps.load(tmp_path / d / r["timesteps"])
            for d, r in (("one", one), ("two", two)))
    assert a.ids == b.ids and np.array_equal(a.offsets, b.offsets)
    scale = np.abs(a.local).max() + np.abs(a.cross).max()
    np.testing.assert_allclose(b.local, a.local, rtol=1e-4, atol=1e-5 * scale)
    np.testing.assert_allclose(b.cross, a.cross, rtol=1e-4, atol=1e-5 * scale)
    assert (a.local != 0).all()  # every rank's demos arrived, none left at the zeros
    removed = [sum(s["stop"] - s["start"] for f in r["frames"] for s in f["stretches"]
                   if not s["kept"]) for r in (one, two)]
    assert removed[0] == removed[1] > 0
