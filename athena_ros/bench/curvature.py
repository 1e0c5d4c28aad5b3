"""The curvature as a noise source (issue 34 item 5): one policy, one set of features, the
inverse-Hessian step changed alone, judged by the harmful AUC per defect kind.

``python -m athena_ros.bench.curvature SEED_DIR`` reads a seed directory of ``bench decompose``
(its demos, rollouts and full-data policy; the study's ``decompose_settings.json`` one level
up), featurizes the policy once with draw set 0 (the features are kept under
``SEED_DIR/curvature/features`` until the study is done) and scores the same features with

* RTA (Eq. 6) at several ranks r and damping scales (lambda = scale x mean eigenvalue);
* RTA with the complement kept (``hessian.complement``: the exact inverse of
  ``V_r S_r^2 V_r^T + lambda I`` by Woodbury, ``(1/lambda)(I - V_r V_r^T)`` added);
* the dense projected inverse (Eq. 3) at the same dampings;
* the identity (plain dot products of the projected gradients).

Per variant: the S matrix (``SEED_DIR/curvature/<variant>.npz``, skipped when it exists, so a
killed run resumes), the AUC within strata of MII, Global and per-task scores per harmful
kind, and the Spearman of the MII scores against the shipped setting's and the dense one's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

SHIPPED = "rta_r128_d0.1"


@dataclasses.dataclass
class Identity:
    """No curvature: ``phi_te . phi_tr``."""

    def score(self, phi_te: np.ndarray, phi_tr: np.ndarray, device: Any = None) -> np.ndarray:
        return np.asarray(phi_te, dtype=np.float64) @ np.asarray(phi_tr, dtype=np.float64).T


def variants(ranks: list[int], dampings: list[float], dense: bool) -> dict[str, dict[str, Any]]:
    """Variant name -> HessianConfig overrides (``{"method": "identity"}`` for the identity)."""
    out: dict[str, dict[str, Any]] = {"identity": {"method": "identity"}}
    for scale in dampings:
        for r in ranks:
            out[f"rta_r{r}_d{scale:g}"] = {"method": "rta", "rank": r, "damping_scale": scale}
            out[f"rta+compl_r{r}_d{scale:g}"] = {"method": "rta", "rank": r,
                                                  "damping_scale": scale, "complement": True}
        if dense:
            out[f"dense_d{scale:g}"] = {"method": "dense", "damping_scale": scale}
    return out


def _hessian(cfg: Any, over: dict[str, Any], feats: Any, fits: dict[int, Any]) -> Any:
    """The variant's inverse-Hessian step. RTA's V_r and S_r do not depend on the damping, so
    one fit per rank serves every damping scale and the complement (``fits``, by rank)."""
    from athena_ros.influence.rta import fit_hessian

    if over["method"] == "identity":
        return Identity()

    def fit(hcfg: Any) -> Any:
        return fit_hessian(lambda: feats.train.iter_blocks(feats.demo_ids, cfg.store.block_rows),
                           hcfg, dim=feats.train.feature_dim)

    hcfg = dataclasses.replace(cfg.hessian, **over)
    if over["method"] != "rta" or hcfg.damping is not None:
        return fit(hcfg)
    if hcfg.rank not in fits:
        fits[hcfg.rank] = (fit(dataclasses.replace(hcfg, complement=False)), hcfg.damping_scale)
    base, scale = fits[hcfg.rank]
    return dataclasses.replace(base, damping=base.damping * hcfg.damping_scale / scale,
                               complement=hcfg.complement)


def _matrix(seed_dir: Path, s: dict[str, Any], name: str, over: dict[str, Any], feats: Any,
            fits: dict[int, Any]) -> Path:
    """S of one variant from the kept features (saved once)."""
    from athena_ros.influence.config import InfluenceConfig
    from athena_ros.influence.score import episode_scores

    from .decompose_scores import _episodes, _save

    out = seed_dir / "curvature" / f"{name}.npz"
    if out.exists():
        return out
    cfg = InfluenceConfig.from_yaml(s["influence"])
    t0, c0 = time.monotonic(), time.process_time()
    hessian = _hessian(cfg, over, feats, fits)
    sign = 1.0 if cfg.featurize.test_quantity == "rollout_loss" else -1.0
    s_matrix = sign * episode_scores(hessian, feats.test.summed(feats.rollout_ids),
                                     feats.train.summed(feats.demo_ids))
    demos, rollouts = _episodes(str(seed_dir / "data"))
    lengths = np.array([feats.train.rows(e).shape[0] for e in feats.demo_ids], dtype=np.float64)
    _save(out, s_matrix, lengths, demos, rollouts,
          {"variant": name, **over, "wall": time.monotonic() - t0,
           "cpu": time.process_time() - c0,
           "damping": getattr(hessian, "damping", None)})
    return out


def study(seed_dir: Path, ranks: list[int], dampings: list[float], dense: bool,
          keep_features: bool = False) -> dict[str, Any]:
    """Every variant's S (made once), then its AUCs and Spearman correlations."""
    from scipy.stats import spearmanr

    from .decompose_regime import KIND_METHODS, _kinds, _local
    from .decompose_scores import _episodes, featurized_s
    from .decompose_stats import rollout_set, scores

    s = json.loads((seed_dir.parent / "decompose_settings.json").read_text())
    todo = variants(ranks, dampings, dense)
    root = seed_dir / "curvature" / "features"
    if not all((seed_dir / "curvature" / f"{n}.npz").exists() for n in todo):
        feats = featurized_s(seed_dir, s, seed_dir / "ckpt" / "full", 0, root,
                             seed_dir / "curvature" / "features_s.npz")
        fits: dict[int, Any] = {}
        for name, over in todo.items():
            _matrix(seed_dir, s, name, over, feats, fits)
            logger.info("curvature %s: %s done", seed_dir, name)
    if not keep_features:
        shutil.rmtree(root, ignore_errors=True)
    from athena_ros.influence.config import InfluenceConfig

    mii = InfluenceConfig.from_yaml(s["influence"]).mii
    demos, _ = _episodes(str(seed_dir / "data"))
    by_id = {d.episode_id: d for d in demos}
    harmful = tuple(s.get("harmful") or ("jitter",))
    rows: dict[str, Any] = {}
    mii_scores: dict[str, np.ndarray] = {}
    for name in todo:
        with np.load(seed_dir / "curvature" / f"{name}.npz") as z:
            entry = {k: z[k] for k in z.files}
        eps = [by_id[str(i)] for i in entry["demo_ids"]]
        facts = ([e.ground_truth.get("defect") for e in eps], [e.length for e in eps],
                 [e.task for e in eps])
        a = rollout_set(entry["rollout_ids"], s["rollouts"], "A")
        row: dict[str, Any] = {"meta": json.loads(str(entry["meta"]))}
        for label, method in KIND_METHODS.items():
            x = _local(entry, a, mii) if method == "local" else scores(entry, a, label, mii)
            row[label] = _kinds(x, facts, harmful)
            if label == "athena":
                mii_scores[name] = x
        rows[name] = row
    for name, row in rows.items():
        for ref in (SHIPPED, *(n for n in rows if n.startswith("dense_d0.1"))):
            if ref in mii_scores:
                row[f"spearman_vs_{ref}"] = float(spearmanr(mii_scores[name],
                                                            mii_scores[ref]).statistic)
    return {"seed_dir": str(seed_dir), "harmful": list(harmful), "variants": rows}


def markdown(results: list[dict[str, Any]]) -> str:
    """One table: per variant, the AUC (all kinds, blind) of MII per seed directory, the mean,
    and the Spearman against the shipped RTA."""
    from .common import markdown_table

    names = list(results[0]["variants"])

    def f(x: Any) -> str:
        return "-" if x is None else f"{x:.2f}"

    rows = []
    for name in names:
        per = [r["variants"][name] for r in results]
        cells = [name]
        for method in ("athena", "global"):
            for kind in ("all", "blind"):
                vals = [p[method].get(kind) for p in per]
                got = [v for v in vals if v is not None]
                cells.append(" / ".join(f(v) for v in vals) + (
                    f" (mean {np.mean(got):.2f}, worst {min(got):.2f})" if len(got) > 1 else ""))
        cells.append(" / ".join(f(p.get(f"spearman_vs_{SHIPPED}")) for p in per))
        cells.append(" / ".join(f(p["meta"].get("cpu")) for p in per))
        rows.append(cells)
    return markdown_table(["variant", "MII AUC all", "MII AUC blind", "Global AUC all",
                           "Global AUC blind", f"Spearman MII vs {SHIPPED}",
                           "fit + score CPU s"], rows)


def main(argv: list[str] | None = None) -> int:
    import torch

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("seed_dirs", nargs="+", type=Path)
    parser.add_argument("--ranks", type=int, nargs="+", default=[32, 128, 512])
    parser.add_argument("--dampings", type=float, nargs="+", default=[0.01, 0.1, 1.0])
    parser.add_argument("--dense", action="store_true",
                        help="Also the dense inverse (O(N P^2) per damping: slow at P > 10^4).")
    parser.add_argument("--keep-features", action="store_true")
    parser.add_argument("--out", default="build/bench/curvature.json")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s", datefmt="%H:%M:%S")
    torch.set_num_threads(1)
    results = [study(d, args.ranks, args.dampings, args.dense, args.keep_features)
               for d in args.seed_dirs]
    from .common import write_json

    write_json(args.out, {"results": results})
    print(markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
