"""The method registry (athena_ros/curation/methods/): one module per method, and the one
default request that every door (CLI, node, loop, make demo, bench) starts from."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
from pathlib import Path

import pytest
import yaml

from athena_ros.cli import build_parser
from athena_ros.curation import methods
from athena_ros.curation import request as R
from athena_ros.curation.methods import registry
from athena_ros.curation.request import CurationRequest
from athena_ros.curation.usable import CurationError

REPO = Path(__file__).resolve().parents[1]


def _verb_defaults(verb: str, *argv: str) -> argparse.Namespace:
    return build_parser().parse_args([verb, *argv])


def door_defaults() -> dict[str, tuple[str, float]]:
    """(method, ratio) that each door curates with when nothing is asked for."""
    from athena_ros.bench.quality_defs import METHODS as BENCH_METHODS
    from athena_ros.nodes.loop import LoopConfig

    cli = CurationRequest.from_namespace(_verb_defaults("curate", "--bags", "d")).resolved()
    node_values = {k: v for k, (v, _) in R.node_parameters().items()}
    node = CurationRequest.from_parameters(node_values, "d").resolved()
    shipped = yaml.safe_load((REPO / "config" / "curator.yaml").read_text())
    params = shipped["curator"]["ros__parameters"]
    node_yaml = CurationRequest.from_parameters(
        {k: v for k, v in params.items() if k in node_values}, "d").resolved()
    loop_cfg = LoopConfig()
    demo = _verb_defaults("loop")  # `make demo` is `athena-ros loop --fresh`
    assert methods.DEFAULT_METHOD in BENCH_METHODS
    return {
        "curate": (cli.method, cli.ratio),
        "curator node": (node.method, node.ratio),
        "config/curator.yaml": (node_yaml.method, node_yaml.ratio),
        "loop": (loop_cfg.method, loop_cfg.rho()),
        "make demo": (demo.method, demo.ratio if demo.ratio is not None
                      else registry.ratio_of(demo.method, demo.rho_file)),
        "bench": (methods.DEFAULT_METHOD, registry.ratio_of(
            methods.DEFAULT_METHOD, REPO / "config" / "quality_rho.yaml")),
    }


def test_every_door_starts_from_the_same_default_request() -> None:
    doors = door_defaults()
    expected = (methods.DEFAULT_METHOD, registry.get(methods.DEFAULT_METHOD).rho)
    assert doors == dict.fromkeys(doors, expected)
    assert expected[1] == registry.load_rhos(REPO / "config/quality_rho.yaml")[expected[0]]


def test_the_curate_service_default_asks_for_the_nodes_ratio() -> None:
    from athena_msgs.srv import Curate

    req = Curate.Request()
    assert req.method == "" and req.ratio < 0  # the node's method at its ratio


def test_each_module_registers_one_method_and_listings_follow_the_registry() -> None:
    package = importlib.import_module("athena_ros.curation.methods")
    modules = [m.name for m in pkgutil.iter_modules(package.__path__) if m.name != "registry"]
    found = {importlib.import_module(f"{package.__name__}.{m}").METHOD.name for m in modules}
    assert found == set(methods.names()) and len(modules) == len(found)
    curate = build_parser()._subparsers._group_actions[0].choices["curate"]
    choices = next(a.choices for a in curate._actions if a.dest == "method")
    assert list(choices) == list(methods.names())
    for name in methods.names():
        assert name in registry.help_text()
    assert methods.names("screened") == (methods.DEFAULT_METHOD,)


def test_a_method_without_what_it_needs_is_refused_by_name(tmp_path: Path) -> None:
    from athena_ros.curation.job import curate

    with pytest.raises(CurationError, match="needs --checkpoint"):
        curate(tmp_path, "athena", 0.3)
    for request in (lambda: curate(tmp_path, "nope", 0.3),
                    lambda: CurationRequest(bags=tmp_path, method="nope", ratio=0.3).check(),
                    lambda: methods.resolve_ratio("nope", 0.3)):
        with pytest.raises(CurationError, match="unknown method 'nope'; choose one of athena"):
            request()
    with pytest.raises(ValueError, match="registered twice"):
        methods.register(registry.Method("jerk", "again", lambda inp: None))


@pytest.mark.parametrize("ratio", [-0.1, 1.0, 1.5])
def test_the_ratio_has_one_bound_at_every_door(ratio: float) -> None:
    from athena_ros.curation.select import select

    for check in (lambda: CurationRequest(bags=Path("d"), ratio=ratio).check(),
                  lambda: methods.resolve_ratio("jerk", ratio),
                  lambda: select(["a"], [1.0], ["t"], ratio)):
        with pytest.raises(CurationError, match=r"in \[0, 1\)"):
            check()
