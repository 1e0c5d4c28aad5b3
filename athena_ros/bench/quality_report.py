"""Report of ``bench quality``: Fig. 4-like success vs rho, Fig. 9-like demos kept per task,
removal precision / recall plots, and the RESULTS.md section (success, paired differences to
ATHENA, kept per task, removal per defect, signal study, targets)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from . import ablate, common, preregister, signal
from .quality_defs import EVAL_SEED, METHODS, defect_order, harmful_of
from .quality_jobs import retrained


def plots(p: dict[str, Any], stem: Path) -> list[str]:
    """Fig. 4-like success vs rho, Fig. 9-like demos kept per task, removal precision/recall."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, methods, full = p["settings"], p["methods"], p["full"]
    harmful = harmful_of(s)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    rhos = s["rhos"]

    fig, ax = plt.subplots(figsize=(6, 4))
    for method, cells in methods.items():
        pts = [(float(r), c["success"]) for r, c in cells.items() if "success" in c]
        if not pts:
            continue
        xs = [x for x, _ in pts]
        ys = [100 * c["mean"] for _, c in pts]
        err = [[100 * (c["mean"] - c["wilson95"][0]) for _, c in pts],
               [100 * (c["wilson95"][1] - c["mean"]) for _, c in pts]]
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=method)
    if full:
        ax.axhline(100 * full["mean"], ls="--", c="k", label="full data")
        ax.axhspan(100 * full["wilson95"][0], 100 * full["wilson95"][1], color="k", alpha=0.08)
    ax.set_xlabel("filtering ratio rho (fraction removed)")
    ax.set_ylabel("mean success over tasks (%)")
    ax.set_xticks(rhos)
    ax.set_title("Curated subsets vs full data (95% Wilson, pooled)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(str(stem) + "_success.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    tasks = s["tasks"]
    fig, axes = plt.subplots(1, len(rhos), figsize=(4.5 * len(rhos), 3.6), squeeze=False)
    width = 0.8 / max(1, len(methods))
    for ax, rho in zip(axes[0], rhos, strict=True):
        for k, (method, cells) in enumerate(methods.items()):
            c = cells.get(f"{rho:g}")
            if c is None:
                continue
            ax.bar([i + k * width for i in range(len(tasks))],
                   [c["kept_per_task"][t] for t in tasks], width, label=method)
        ax.set_xticks([i + 0.4 - width / 2 for i in range(len(tasks))], tasks, rotation=20,
                      fontsize=8)
        ax.set_title(f"demos kept per task, rho={rho:g}")
    axes[0][0].set_ylabel("demos kept (mean over seeds)")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    paths.append(str(stem) + "_kept_per_task.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for method, cells in methods.items():
        xs = [float(r) for r in cells]
        axes[0].plot(xs, [c["precision"] for c in cells.values()], marker="o", label=method)
        axes[1].plot(xs, [c["recall"] for c in cells.values()], marker="o", label=method)
    counts = list(p["defect_counts"].values())
    total = sum(sum(c.values()) for c in counts)
    if total:  # what a random removal's precision is expected to be
        share = sum(c.get(d, 0) for c in counts for d in harmful) / total
        axes[0].axhline(share, ls="--", c="gray", label="harmful share (random)")
    for ax, what in zip(axes, ("precision", "recall"), strict=True):
        ax.set_xlabel("rho")
        ax.set_ylabel(what)
        ax.set_ylim(0, 1)
        ax.set_xticks(rhos)
        ax.set_title(f"{what} of removing harmful demos ({', '.join(harmful)})")
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    paths.append(str(stem) + "_removal.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def _pct(cell: dict[str, Any] | None) -> str:
    if not cell:
        return "-"
    lo, hi = cell["wilson95"]
    text = f"{100 * cell['mean']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"
    if cell["seed_t95"]:
        t_lo, t_hi = cell["seed_t95"]
        text += f" ±{50 * (t_hi - t_lo):.1f}"
    return text


def _frac(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def _diff(d: dict[str, Any] | None) -> str:
    if not d:
        return "-"
    text = f"{100 * d['mean']:+.1f}"
    if d["t95"]:
        text += f" [{100 * d['t95'][0]:+.1f}, {100 * d['t95'][1]:+.1f}]"
    return text


def _subset_rows(s: dict[str, Any], methods: dict[str, Any], rhos: list[str],
                 defects: list[str]) -> tuple[list[list[str]], list[list[str]]]:
    """Rows of the kept-per-task table and of the removal table, per method and rho."""
    kept_rows = []
    removal_rows = []
    for r in rhos:
        for m in s["methods"]:
            c = methods.get(m, {}).get(r)
            if c is None:
                continue
            kept_rows.append([f"{m} @ {r}", *[f"{c['kept_per_task'][t]:.1f} / "
                                              f"{c['total_per_task'][t]:.0f}"
                                              for t in s["tasks"]],
                              f"{c['min_kept_fraction']:.2f}"])
            removal_rows.append([f"{m} @ {r}", f"{c['precision']:.2f}", f"{c['recall']:.2f}",
                                 *[_frac(c["removed_fraction_by_defect"].get(d))
                                   for d in defects]])
    return kept_rows, removal_rows


def _setup(s: dict[str, Any], rollouts: list[dict[str, Any]]) -> str:
    """The "Setup:" paragraph: data, policy, rollouts and evaluation of the study."""
    return (
        f"Setup: tasks {', '.join(s['tasks'])}; "
        + (f"the demos of `{s['dataset']}` with the ground truth `{s['truth']}`"
           if s.get("dataset") else
           f"{s['demos']} demos per task from the defect mix `{s['mix']}` (dataset seed = "
           "repetition seed)")
        + f"; policy preset `{s['preset']}`, "
        f"{s['steps']} steps, batch {s['batch_size']}, weight EMA {s.get('ema', 0.0)}, "
        f"arm-state noise "
        f"{s.get('state_noise', 0.0)} rad, training seed = repetition seed, the "
        f"same for every subset; {s['rollouts']} labeled rollouts per task of the full-data "
        f"policy for the rollout-based methods (influence config `{s['influence']}`); every policy "
        f"evaluated on {s['eval_episodes']} episodes per task (seeds {EVAL_SEED}.."
        f"{EVAL_SEED + s['eval_episodes'] - 1}, the same for all); rho = fraction of demos "
        f"removed. Full-data rollout success used for curation: "
        + (", ".join(f"seed {r['seed']}: {100 * r['mean_success']:.0f}%" for r in rollouts)
           or "-") + "."
    )


def markdown(p: dict[str, Any]) -> str:
    s, methods, full = p["settings"], p["methods"], p["full"]
    harmful = harmful_of(s)
    defects = defect_order(d for c in p["defect_counts"].values() for d in c)
    rhos = [f"{r:g}" for r in s["rhos"]]
    done_seeds = full["seeds"] if full else 0
    success_rows = [["full data (rho=0)", *[_pct(full)] * len(rhos)]]
    success_rows += [[m, *[_pct(methods.get(m, {}).get(r, {}).get("success")) for r in rhos]]
                     for m in s["methods"]]
    kept_rows, removal_rows = _subset_rows(s, methods, rhos, defects)
    paired_rows = [[m, *[_diff(methods.get(m, {}).get(r, {}).get("minus_athena")) for r in rhos]]
                   for m in s["methods"] if m != "athena"]
    paired_rows.insert(0, ["full data", *[
        _diff(methods.get("athena", {}).get(r, {}).get("full_minus_athena")) for r in rhos]])
    rollouts = [r for r in p["runs"] if r["method"] == "rollouts"]
    evaluated = sum(1 for r in p["runs"] if r["method"] != "rollouts" and "mean_success" in r)
    planned = len(s["seeds"]) * (1 + len(retrained(s))) if s.get("retrain", True) else 0
    curated = sorted({r["seed"] for r in p["runs"] if r["method"] in METHODS})
    lines = [
        f"Command: `{p['command']}`  \nMachine: {p['machine']}  \nDate: {p['date']}  \n"
        f"Mode: {s['mode']}; wall time of this invocation {p['wall_seconds'] / 60:.1f} min; "
        f"policies evaluated: {evaluated} of {planned} (full-data: {done_seeds} of "
        f"{len(s['seeds'])} seeds); seeds curated: {curated or 'none yet'}"
        f"{'; failed jobs: ' + str(p['failed_jobs']) if p['failed_jobs'] else ''}.",
        "",
        _setup(s, rollouts),
        "",
        "Signal study (before retraining; mean over seeds): how well each ranking puts the "
        f"harmful demos ({', '.join(harmful)}) first for removal, against the "
        f"{'given' if s.get('dataset') else 'simulator' + chr(39) + 's'} ground truth. "
        "ROC-AUC = P(a harmful demo scores below a benign one); with length "
        "controlled: only pairs within the same task and length tercile, or after regressing "
        "length out of the scores within each task:",
        "",
        signal.markdown(p["signal"], s["rhos"]),
        "",
        signal.per_seed_markdown(p["signal"], harmful),
        "",
    ]
    if p["signal"].get("per_seed"):
        chosen = preregister.choose(p["signal"]["per_seed"], s["rhos"], s["methods"])
        registered = s.get("method_rho") if s.get("rho_file") else None
        lines += ["Youden's J of each cut (harmful share removed - benign share removed), mean "
                  "(worst) over the seeds, and the rho `--preregister` picks from them"
                  + (f" (this run retrains at `{s['rho_file']}`'s, chosen on the development "
                     "seeds)" if registered else "") + ":", "",
                  preregister.markdown(chosen, p["signal"]["per_seed"], s["rhos"], registered),
                  ""]
    if p.get("ablations"):
        lines += ["Influence ablations (`--ablations`; ATHENA's ranking under each option of "
                  "the influence config, the same prepared seeds):", "",
                  ablate.markdown(p["ablations"]), ""]
    if planned:
        lines += [
            "Mean success over tasks, % (mean over seeds) [pooled 95% Wilson interval over all "
            "evaluation episodes] ±half-width of the 95% t-interval over seeds:",
            "",
            common.markdown_table(["method", *[f"rho={r}" for r in rhos]], success_rows),
            "",
            ("Paired difference to ATHENA at its pre-registered rho "
             f"({s['method_rho']['athena']:g}), each method at its own"
             if s.get("method_rho") and "athena" in s["method_rho"]
             else "Paired difference to ATHENA at the same rho")
            + ", points (mean over seeds) [95% t-interval over seeds]; negative = below ATHENA:",
            "",
            common.markdown_table(["method - ATHENA", *[f"rho={r}" for r in rhos]],
                                  paired_rows),
            "",
        ]
    lines += [
        "Demos kept per task (mean over seeds) / total, and the smallest kept fraction of any "
        "task in any seed (0 = the task was dropped; Fig. 9):",
        "",
        common.markdown_table(["method @ rho", *s["tasks"], "min kept fraction"], kept_rows),
        "",
        f"Removal of the harmful demos ({', '.join(harmful)}) against the ground "
        "truth: precision = harmful among removed, recall = removed among harmful; then the "
        "fraction of each defect's demos removed:",
        "",
        common.markdown_table(["method @ rho", "precision", "recall",
                               *[f"removed {d}" for d in defects]], removal_rows),
        "",
        "Targets:",
        "",
    ]
    lines += [f"- {t['target']}: {t['figures']}: {'met' if t['met'] else 'MISSED'}"
              for t in p["targets"]] or ["- not measured yet"]
    lines += ["", "Plots: " + ", ".join(f"`{x}`" for x in p["plots"]) + "; JSON: every "
              "per-seed run under `runs`."]
    return "\n".join(lines)
