"""The RESULTS.md section of ``athena-ros bench hessian`` (:mod:`athena_ros.bench.hessian`)."""

from __future__ import annotations

from typing import Any

from . import common


def markdown(p: dict[str, Any]) -> str:
    """The RESULTS.md section of a ``bench hessian`` payload: the table, how it was measured,
    and the verdict on the targets."""
    a = p["args"]
    table = common.markdown_table(
        ["N", "P", "r", "RTA dtype", "dense s", "RTA s (speedup)", "RTA+compl. s (speedup)",
         "one pass s (RTA / one pass)", "agreement RTA / +compl.",
         "peak RSS MB dense / RTA / +compl.", "incremental MB dense / RTA / +compl.",
         "load avg"],
        [[s["n"], s["dim"], s["rank"], s.get("rta_dtype", "float32"),
          f"{s['dense_time_s']:.2f}" + (" (extrapolated)" if s.get("dense_extrapolated")
                                         else ""),
          _cell(s, "rta", "{t:.2f} ({x:.1f}x)"), _cell(s, "compl", "{t:.2f} ({x:.1f}x)"),
          _onepass(s),
          f"{_cell(s, 'rta', '{a:.1f}%')} / {_cell(s, 'compl', '{a:.1f}%')}",
          f"{_cell(s, 'dense', '{m:.0f}')} / {_cell(s, 'rta', '{m:.0f}')} / "
          f"{_cell(s, 'compl', '{m:.0f}')}",
          f"{_cell(s, 'dense', '{i:.0f}')} / {_cell(s, 'rta', '{i:.0f}')} / "
          f"{_cell(s, 'compl', '{i:.0f}')}", f"{s['loadavg_1min']:.1f}"]
         for s in p["summary"]],
    )
    parts = [
        f"- N={s['n']}, P={s['dim']}: dense = Gram of the first {s['dense_gram_rows']} rows "
        f"(measured {s['dense_gram_s']:.2f} s) x N / {s['dense_gram_rows']} + Cholesky "
        f"{s['dense_cholesky_s']:.2f} s + scoring {s['dense_score_s']:.2f} s"
        + (" (both measured at full P)" if s.get("dense_cholesky_dim", s["dim"]) == s["dim"]
           else f" (both measured on the leading {s['dense_cholesky_dim']} x "
           f"{s['dense_cholesky_dim']} block of that damped Gram, scaled by "
           f"(P / {s['dense_cholesky_dim']})^3 and ^2)")
        for s in p["summary"] if s.get("dense_extrapolated") and s["rta_dtype"] == "float32"]
    extrapolated = (
        "\n\nDense times marked extrapolated (P above "
        f"{a.get('dense_max_dim')}, where the O(N P^2) Gram would take too long here) are "
        "built from measured parts; no dense selection exists there, so no agreement is "
        "listed (agreement at smaller P is in the other tables):\n" + "\n".join(parts)
    ) if parts else ""
    return (
        f"Command: `{p['command']}`  \nMachine: {p['machine']}  \nDate: {p['date']}\n\n"
        f"Synthetic G, singular values i^-{a['decay']} over min(P, 1024) random orthonormal "
        f"directions, float32, streamed from disk in blocks of {a['block_rows']} rows (read ahead "
        f"by a thread, 3 buffers); demos of "
        f"{a['episode_len']} rows, {a['rollouts']} rollouts with random +/-1 returns. RTA: "
        f"p={a['oversampling']}, q={a['power_iters']}; damping rule "
        f"0.1 * trace(G^T G) / P for both. Time = fit + S[j, i] + Eq. 2, median of {a['reps']} "
        f"reps timed interleaved in one process (1-minute load average listed; the 2 cores are "
        f"shared with other jobs). One pass = the bare streamed `G^T (G Q)` with Q of RTA's "
        f"width r + p (`rta.one_pass`), RTA's floor. "
        f"Agreement = overlap of the top-50% demo selections (Eq. 2 ranking) with dense. Peak "
        f"memory: ru_maxrss of a fresh process per method (one rep); incremental = peak minus RSS "
        f"after "
        f"loading the summed features.{extrapolated}\n\n{table}\n{_verdict(p['summary'])}"
    )


def _onepass(s: dict[str, Any]) -> str:
    if "onepass_time_s" not in s:
        return "-"
    return f"{s['onepass_time_s']:.2f} ({s['rta_time_s'] / s['onepass_time_s']:.2f}x)"


def _cell(s: dict[str, Any], key: str, fmt: str) -> str:
    if f"{key}_time_s" not in s:
        return "-"
    agreement = s.get(f"{key}_agreement_top50")
    if "{a" in fmt and agreement is None:
        return "-"
    return fmt.format(t=s[f"{key}_time_s"], x=s[f"{key}_speedup_vs_dense"],
                      a=100 * (agreement or 0), m=s[f"{key}_peak_rss_mb"],
                      i=s[f"{key}_incremental_rss_mb"])


def _verdict(summary: list[dict[str, Any]]) -> str:
    """Targets: >= 10x faster with >= 95% top-50% agreement at the largest N, P where
    dense ran; at scale, >= 20x the dense stage and <= 2x one pass at P >= 16384."""
    lines = []
    measured = [s for s in summary if not s.get("dense_extrapolated")]
    if measured:
        n, dim = max((s["n"], s["dim"]) for s in measured)
        lines.append("Target >= 10x faster with >= 95% selection agreement:")
        for s in (s for s in measured if (s["n"], s["dim"]) == (n, dim)):
            for key, name in (("rta", "RTA"), ("compl", "RTA+compl.")):
                if f"{key}_time_s" not in s:
                    continue
                name += f" ({s.get('rta_dtype', 'float32')})"
                ok = s[f"{key}_speedup_vs_dense"] >= 10 and s[f"{key}_agreement_top50"] >= 0.95
                lines.append(
                    f"- N={n}, P={dim}, r={s['rank']}, {name}: "
                    f"{s[f'{key}_speedup_vs_dense']:.1f}x, "
                    f"{100 * s[f'{key}_agreement_top50']:.1f}% agreement: "
                    f"{'met' if ok else 'MISSED'}"
                )
    big = [s for s in summary if s["dim"] >= 16384 and "onepass_time_s" in s]
    if big:
        lines.append("Target at P >= 16384: RTA >= 20x the dense stage and <= 2x one pass:")
        for s in big:
            ratio = s["rta_time_s"] / s["onepass_time_s"]
            ok = s["rta_speedup_vs_dense"] >= 20 and ratio <= 2
            mark = " (dense extrapolated)" if s.get("dense_extrapolated") else ""
            lines.append(f"- N={s['n']}, P={s['dim']}, r={s['rank']}: "
                         f"{s['rta_speedup_vs_dense']:.1f}x dense{mark}, {ratio:.2f}x one pass: "
                         f"{'met' if ok else 'MISSED'}")
    return "\n" + "\n".join(lines) + "\n"
