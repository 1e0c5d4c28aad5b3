"""Pre-registered filtering ratios: each method's rho, fixed on development seeds before an
evaluation run (``bench quality --preregister FILE``, then ``--rho-file FILE``).

From the signal study of the development seeds (``bench.signal``), for method m, seed s and
each rho of the grid, Youden's J of the cut:

    J_s(rho) = (harmful demos removed) / (harmful demos) - (benign removed) / (benign demos)

    rho*_m = argmax_rho  mean_s J_s(rho),  ties to the higher min_s J_s(rho), then the lower rho

J is the removal's gain over chance at that cut (0 for any rho of a random ranking), so it
needs no retraining; it says nothing of what a removed benign demo costs the policy, which
only the retrained success shows. Methods with no J on every seed (none of them removes a
demo) get no rho. ``random`` is given ATHENA's rho, because the benchmark's target compares
the two at the same rho.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

#: The method whose rho Random gets.
ANCHOR = "athena"


def choose(per_seed: dict[str, dict[str, dict[str, Any]]], rhos: list[float],
           methods: list[str]) -> dict[str, dict[str, Any]]:
    """Per method: its rho* and the mean and worst J there, from the study's ``per_seed`` rows
    (seed -> method -> ``youden_<rho>``)."""
    out: dict[str, dict[str, Any]] = {}
    for method in methods:
        best = None
        for rho in sorted(rhos):
            js = [rows[method].get(f"youden_{rho:g}") for rows in per_seed.values()
                  if method in rows]
            if not js or any(j is None for j in js):
                continue
            key = (round(sum(js) / len(js), 12), round(min(js), 12), -rho)
            if best is None or key > best[0]:
                best = (key, {"rho": rho, "mean_j": sum(js) / len(js), "worst_j": min(js),
                              "seeds": len(js)})
        if best is not None:
            out[method] = best[1]
    if "random" in methods and ANCHOR in out:
        rho = out[ANCHOR]["rho"]
        js = [rows["random"].get(f"youden_{rho:g}") for rows in per_seed.values()
              if "random" in rows]
        js = [j for j in js if j is not None]
        out["random"] = {"rho": rho, "note": f"{ANCHOR}'s rho (compared at the same rho)",
                         **({"mean_j": sum(js) / len(js), "worst_j": min(js),
                             "seeds": len(js)} if js else {})}
    return out


def write(path: Path | str, chosen: dict[str, dict[str, Any]], seeds: list[int],
          command: str) -> None:
    """The pre-registration as YAML: ``rho: {method: rho}`` and how each was chosen."""
    doc = {"rho": {m: float(c["rho"]) for m, c in chosen.items()},
           "chosen_on": {"seeds": [int(s) for s in seeds], "command": command,
                         "rule": "argmax over rho of the mean Youden J over the seeds, ties "
                                 "to the higher worst seed, then the lower rho "
                                 "(athena_ros.bench.preregister)"},
           "figures": {m: {k: (round(v, 4) if isinstance(v, float) else v)
                           for k, v in c.items() if k != "rho"} for m, c in chosen.items()}}
    Path(path).write_text("# Written by `athena-ros bench quality --preregister`; do not edit "
                          "after an evaluation run has read it.\n"
                          + yaml.safe_dump(doc, sort_keys=False))


def load(path: Path | str) -> dict[str, float]:
    """``method -> rho`` of a pre-registration file (:func:`athena_ros.curation.methods.
    registry.load_rhos`); refused (SystemExit) when malformed."""
    from athena_ros.curation.methods.registry import load_rhos
    from athena_ros.curation.usable import CurationError

    try:
        return load_rhos(path)
    except CurationError as exc:
        raise SystemExit(str(exc)) from None


def markdown(chosen: dict[str, dict[str, Any]], per_seed: dict[str, dict[str, dict[str, Any]]],
             rhos: list[float], registered: dict[str, float] | None = None) -> str:
    """Mean (worst) J over the seeds at each rho, and the rho the rule picks from them; with
    ``registered`` (a run that retrains at a pre-registration) that rho beside it, so the
    seeds' own pick is not mistaken for the pre-registered one."""
    from .common import markdown_table

    rows = []
    for method in sorted({m for rows_ in per_seed.values() for m in rows_}):
        cells = []
        for rho in sorted(rhos):
            js = [r[method].get(f"youden_{rho:g}") for r in per_seed.values() if method in r]
            js = [j for j in js if j is not None]
            cells.append(f"{sum(js) / len(js):.2f} ({min(js):.2f})" if js else "-")
        rho = chosen.get(method, {}).get("rho")
        cells.append("-" if rho is None else f"**{rho:g}**")
        if registered is not None:
            cells.append(f"{registered[method]:g}" if method in registered else "-")
        rows.append([method, *cells])
    header = ["method", *[f"J @ rho={r:g}" for r in sorted(rhos)]]
    if registered is None:
        return markdown_table([*header, "pre-registered rho"], rows)
    return markdown_table([*header, "rho these seeds pick", "pre-registered rho (retrained at)"],
                          rows)
