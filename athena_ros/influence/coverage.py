"""How much of a model Eq. 5's features see: the share of its parameters that projected layers
hold, by module type, and the names of the parameters left out.

The influence scores (Eq. 2, Prop. 4.1) are built from the projected layers' gradients only,
so a model whose attention or embeddings are not projected is scored on the rest of it. The
report travels with every result (the curation JSON, its HTML page, the log); below
``projection.min_coverage`` it carries a warning that the curator also puts on /diagnostics.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

from torch import nn

from .layers import ProjectedLayer, covered_elements

logger = logging.getLogger(__name__)

#: Names listed in a warning before "and N more".
LISTED = 12


def coverage_report(
    model: nn.Module,
    layers: Sequence[ProjectedLayer],
    excluded: Mapping[str, str] | None = None,
    min_coverage: float = 0.0,
) -> dict[str, Any]:
    """The coverage of ``model`` by ``layers``: ``projected`` and ``total`` parameters (the
    trainable ones and any projected), ``share``, ``by_type`` (module type -> projected,
    total), ``not_projected`` (parameter names), ``excluded`` (layer -> why it was left out),
    ``layers``, ``feature_dim`` and ``warning`` ('' at or above ``min_coverage``)."""
    done = covered_elements(layers)
    by_type: dict[str, dict[str, int]] = {}
    missing: list[str] = []
    seen: set[int] = set()
    for mod_name, mod in model.named_modules():
        for p_name, p in mod.named_parameters(recurse=False):
            if id(p) in seen or not (p.requires_grad or id(p) in done):
                continue
            seen.add(id(p))
            row = by_type.setdefault(type_name(mod), {"projected": 0, "total": 0})
            row["projected"] += done.get(id(p), 0)
            row["total"] += p.numel()
            if done.get(id(p), 0) < p.numel():
                missing.append(f"{mod_name}.{p_name}" if mod_name else p_name)
    projected = sum(r["projected"] for r in by_type.values())
    total = max(1, sum(r["total"] for r in by_type.values()))
    share = projected / total
    report: dict[str, Any] = {
        "projected": projected, "total": total, "share": share,
        "by_type": dict(sorted(by_type.items())), "not_projected": missing,
        "excluded": dict(excluded or {}), "layers": len(layers),
        "feature_dim": sum(layer.feature_dim for layer in layers),
        "min_coverage": float(min_coverage), "warning": "",
    }
    if share < min_coverage:
        report["warning"] = (
            f"projected layers hold {100 * share:.2f}% of {type(model).__name__}'s "
            f"{total} parameters, below projection.min_coverage {100 * min_coverage:.0f}%: "
            f"the influence scores see only their gradients (Eq. 5); not projected: "
            f"{listed(missing)}")
    return report


def type_name(module: nn.Module) -> str:
    """The module's type; attention's ``out_proj`` (torch's NonDynamicallyQuantizableLinear)
    counts as part of its MultiheadAttention."""
    name = type(module).__name__
    return "MultiheadAttention" if name == "NonDynamicallyQuantizableLinear" else name


def listed(names: Sequence[str]) -> str:
    """The first :data:`LISTED` names and how many more."""
    more = len(names) - LISTED
    return ", ".join(names[:LISTED]) + (f" and {more} more" if more > 0 else "") or "none"


def describe(report: Mapping[str, Any]) -> str:
    """One line: layers, P, the share and each module type's share."""
    types = "; ".join(f"{t} {r['projected']}/{r['total']}" for t, r in report["by_type"].items())
    return (f"projecting {report['layers']} layers, P={report['feature_dim']}; projected "
            f"layers hold {report['projected']} of {report['total']} parameters "
            f"({100 * report['share']:.2f}%) [{types}]"
            + (f"; not projected: {listed(report['not_projected'])}"
               if report["not_projected"] else ""))


def coverage_warnings(report: Mapping[str, Any]) -> list[str]:
    """The report's warnings as a result lists them: each excluded layer, then the coverage
    below ``projection.min_coverage``."""
    out = [f"layer {name} excluded from the projection: {why}"
           for name, why in (report.get("excluded") or {}).items()]
    return out + ([report["warning"]] if report.get("warning") else [])


def log_report(report: Mapping[str, Any], log: logging.Logger = logger) -> None:
    """The report as an INFO line, its exclusions and its warning as WARNING lines."""
    log.info("%s", describe(report))
    for name, why in report["excluded"].items():
        log.warning("layer %s excluded from the projection: %s", name, why)
    if report["warning"]:
        log.warning("%s", report["warning"])
