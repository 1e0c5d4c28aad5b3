"""One curation request, every door made from it: the CLI's flags, the curator node's
parameters (and config/curator.yaml), and the request torchrun's ranks read."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
import yaml

from athena_ros.cli import build_parser
from athena_ros.curation import request as R
from athena_ros.curation.launch import rank_job
from athena_ros.curation.methods import names as method_names
from athena_ros.curation.request import CurationRequest
from athena_ros.curation.usable import CurationError
from athena_ros.influence.config import InfluenceConfig

YAML = Path(__file__).resolve().parents[1] / "config" / "curator.yaml"
# The node's own parameters, beside the request's fields.
NODE_ONLY = {"bag_root", "dataset", "influence_config", "curate_on_start", "result_topic",
             "threads", "nice", "max_queued"}


def _curate_parser():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "verb")
    return sub.choices["curate"]


def _doors() -> dict[str, set[str]]:
    """The request field names each door carries."""
    parser = _curate_parser()
    return {
        "argparse": {a.dest for a in parser._actions},
        "node": set(R.node_parameters()),
        "rank": set(rank_job(CurationRequest(bags=Path("b")), InfluenceConfig())["request"]),
    }


def test_the_yaml_lists_the_node_parameters_with_their_defaults_and_choices() -> None:
    params = yaml.safe_load(YAML.read_text())["curator"]["ros__parameters"]
    assert set(params) == set(R.node_parameters()) | NODE_ONLY
    for name, (default, _) in R.node_parameters().items():
        assert params[name] == default, name
    comments = dict(re.findall(r"^\s+(\w+):[^#\n]*#\s*(.*)$", YAML.read_text(), re.M))
    for f in dataclasses.fields(CurationRequest):
        if "choices" in f.metadata:  # every choice, in order, and nothing else
            listed = comments[f.name].split(":")[0].split(" | ")
            assert listed == list(f.metadata["choices"]), f.name
    assert R.LAUNCHERS == ("none", "torchrun") and "cupid" in method_names()


def test_every_field_reaches_every_door() -> None:
    doors = _doors()
    for f in dataclasses.fields(CurationRequest):
        assert f.metadata["help"], f.name
        assert f.name in doors["argparse"] and f.name in doors["rank"], f.name
        assert f.name in doors["node"] or f.metadata.get("node"), f.name
    assert [f.name for f in dataclasses.fields(CurationRequest) if f.name not in doors["node"]
            ] == ["bags"]  # the node names it <bag_root>/<dataset>, per request


def test_a_request_survives_every_door() -> None:
    req = CurationRequest(bags=Path("/d/ds"), method="cupid", ratio=0.4,
                          checkpoint=Path("/c"), mapping="interbotix_aloha", task="t",
                          adapter="pkg.mod:make", exclude_flagged=True, min_rollouts=3,
                          launcher="torchrun", nproc=3, device="cpu", out=Path("/o/r.json"),
                          cache_dir=Path("/cache"), export="lerobot", export_to=Path("/e"))
    argv = ["curate"]
    for f in dataclasses.fields(req):
        value = getattr(req, f.name)
        flag = "--" + f.name.replace("_", "-")
        argv += [flag] if value is True else [flag, str(value)]
    assert CurationRequest.from_namespace(build_parser().parse_args(argv)) == req
    assert CurationRequest.from_dict(rank_job(req, InfluenceConfig())["request"]) == req
    values = {k: v for k, v in req.to_dict().items() if k in R.node_parameters()}
    assert CurationRequest.from_parameters(values, "/d/ds") == req
    defaults = {k: d for k, (d, _) in R.node_parameters().items()}
    assert CurationRequest.from_parameters(defaults, "/d/ds") == CurationRequest(
        bags=Path("/d/ds"), checkpoint=Path("bags/sim_demo_policy"))
    assert CurationRequest.from_namespace(build_parser().parse_args(
        ["curate", "--bags", "/d/ds"])) == CurationRequest(bags=Path("/d/ds"))
    assert req.report_dir() == Path("/o")
    assert CurationRequest(bags=Path("/d/ds")).report_dir() == Path("/d/ds_report")


def test_a_field_added_to_the_dataclass_reaches_all_doors(monkeypatch) -> None:
    extended = dataclasses.make_dataclass(
        "CurationRequest",
        [("planted", int, dataclasses.field(default=7, metadata={"help": "a new option"}))],
        bases=(CurationRequest,), frozen=True)
    monkeypatch.setattr(R, "CurationRequest", extended)
    assert "planted" in _doors()["argparse"]
    assert R.node_parameters()["planted"] == (7, "a new option")
    req = extended(bags=Path("b"), planted=9)
    job = rank_job(req, InfluenceConfig())
    assert job["request"]["planted"] == 9 and extended.from_dict(job["request"]) == req
    args = _curate_parser().parse_args(["--bags", "b", "--planted", "9"])
    assert extended.from_namespace(args) == req
    assert extended.from_parameters({"planted": 9}, "b") == req
    params = yaml.safe_load(YAML.read_text())["curator"]["ros__parameters"]
    assert set(params) != set(R.node_parameters()) | NODE_ONLY  # the YAML check sees it


def test_bad_requests_are_refused() -> None:
    for bad in ({"method": "vibes"}, {"ratio": 1.0}, {"launcher": "mpirun"}, {"nproc": 0}):
        with pytest.raises(CurationError):
            CurationRequest(bags=Path("b"), **bad).check()
    with pytest.raises(ValueError, match="unknown"):
        CurationRequest.from_dict({"bags": "b", "nope": 1})
    with pytest.raises(ValueError, match="true or false"):
        CurationRequest.from_dict({"bags": "b", "exclude_flagged": "yes"})
