"""Pre-registered ratios (``bench.preregister``): the choice by hand, the file, and how
``bench quality`` uses it."""

from __future__ import annotations

import argparse

import pytest

from athena_ros.bench import preregister, quality
from athena_ros.bench.quality_jobs import retrained


def _rows(**by_method: dict[float, float]) -> dict[str, dict[str, float]]:
    return {m: {f"youden_{r:g}": j for r, j in js.items()} for m, js in by_method.items()}


def test_choice_is_the_best_mean_j_ties_to_the_worst_seed_then_the_lower_rho() -> None:
    per_seed = {
        "100": _rows(athena={0.1: 0.2, 0.3: 0.6, 0.5: 0.5}, jerk={0.1: 0.3, 0.3: 0.3},
                     random={0.1: 0.05, 0.3: -0.1, 0.5: 0.0}),
        "101": _rows(athena={0.1: 0.2, 0.3: 0.4, 0.5: 0.5}, jerk={0.1: 0.3, 0.3: 0.1},
                     random={0.1: 0.0, 0.3: 0.1, 0.5: 0.0}),
        "102": _rows(athena={0.1: 0.2, 0.3: 0.5, 0.5: 0.5}, jerk={0.1: 0.3, 0.3: 0.5},
                     random={0.1: 0.0, 0.3: 0.0, 0.5: 0.0}),
    }
    got = preregister.choose(per_seed, [0.5, 0.1, 0.3], ["athena", "jerk", "random", "tss"])
    # athena: mean J 0.2 / 0.5 / 0.5 at 0.1 / 0.3 / 0.5; 0.3 and 0.5 tie on the mean, 0.5 has
    # the higher worst seed (0.5 against 0.4)
    assert got["athena"] == {"rho": 0.5, "mean_j": pytest.approx(0.5),
                             "worst_j": pytest.approx(0.5), "seeds": 3}
    # jerk: mean 0.3 at both, worst 0.3 vs 0.1 -> 0.1; no J at 0.5 -> not a candidate
    assert got["jerk"]["rho"] == 0.1
    assert got["random"]["rho"] == 0.5 and "athena" in got["random"]["note"]
    assert got["random"]["mean_j"] == pytest.approx(0.0)  # its J at athena's rho
    assert "tss" not in got  # never curated: no rho


def test_a_method_missing_j_on_one_seed_gets_no_rho_there() -> None:
    per_seed = {"100": _rows(athena={0.1: 0.9, 0.3: 0.1}), "101": _rows(athena={0.3: 0.2})}
    assert preregister.choose(per_seed, [0.1, 0.3], ["athena"])["athena"]["rho"] == 0.3


def test_written_file_loads_and_bad_files_are_refused(tmp_path) -> None:
    path = tmp_path / "rho.yaml"
    chosen = {"athena": {"rho": 0.3, "mean_j": 0.51234567, "worst_j": 0.4, "seeds": 3}}
    preregister.write(path, chosen, [100, 101, 102], "athena-ros bench quality ...")
    assert preregister.load(path) == {"athena": 0.3}
    assert "seeds: 3" in path.read_text() and "0.5123" in path.read_text()
    for text in ("rho: {athena: 1.5}\n", "rho: []\n", "- 1\n", ": :\n"):
        path.write_text(text)
        with pytest.raises(SystemExit, match=r"^(cannot read the )?pre-registration "):
            preregister.load(path)
    with pytest.raises(SystemExit, match="^cannot read"):
        preregister.load(tmp_path / "absent.yaml")


def _args(tmp_path, **kw) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    quality.add_arguments(parser)
    return parser.parse_args(["--work", str(tmp_path / "w"), *kw.pop("argv", [])])


def test_quality_retrains_each_method_at_its_rho(tmp_path) -> None:
    path = tmp_path / "rho.yaml"
    path.write_text("rho: {athena: 0.3, random: 0.3, jerk: 0.1, unknown_method: 0.2}\n")
    s = quality.settings(_args(tmp_path, argv=["--rho-file", str(path), "--methods", "athena",
                                               "random", "jerk", "tss"]))
    assert s["method_rho"] == {"athena": 0.3, "random": 0.3, "jerk": 0.1}
    assert s["rhos"] == [0.1, 0.3, 0.5]  # the mode's, with the pre-registered ones
    assert retrained(s) == [(0.1, "jerk"), (0.3, "athena"), (0.3, "random")]
    assert retrained({**s, "retrain_methods": ["athena"]}) == [(0.3, "athena")]


def test_preregister_is_refused_on_evaluation_seeds(tmp_path) -> None:
    s = {"seeds": [100, 3], "rhos": [0.5], "methods": ["athena"]}
    with pytest.raises(SystemExit, match=r"evaluation seeds \[3\]"):
        quality.write_preregistration(str(tmp_path / "x.yaml"), s, {"signal": {}})
    assert not (tmp_path / "x.yaml").exists()


def test_the_table_shows_mean_and_worst_j_and_the_choice() -> None:
    per_seed = {"100": _rows(athena={0.1: 0.2, 0.3: 0.6}), "101": _rows(athena={0.1: 0.4,
                                                                            0.3: 0.2})}
    chosen = preregister.choose(per_seed, [0.1, 0.3], ["athena"])
    text = preregister.markdown(chosen, per_seed, [0.3, 0.1])
    assert "| athena | 0.30 (0.20) | 0.40 (0.20) | **0.3** |" in text
    # An evaluation run shows its seeds' pick beside the rho it retrained at.
    text = preregister.markdown(chosen, per_seed, [0.3, 0.1], {"athena": 0.1})
    assert "rho these seeds pick | pre-registered rho (retrained at) |" in text
    assert "| athena | 0.30 (0.20) | 0.40 (0.20) | **0.3** | 0.1 |" in text


def test_full_mode_retrains_the_target_methods_at_the_shipped_pre_registration(tmp_path) -> None:
    shipped = preregister.load("config/quality_rho.yaml")
    s = quality.settings(_args(tmp_path))
    assert s["seeds"] == [0, 1, 2, 3, 4, 5] and s["rho_file"] == "config/quality_rho.yaml"
    assert s["mix"] == "config/sim_tasks_harmful.yaml" and s["demos"] == 100
    assert s["harmful"] == ["jitter", "blind", "drop"]
    got = dict((m, r) for r, m in retrained(s))
    assert set(got) == set(quality.MODES["full"]["retrain_methods"]) and all(
        got[m] == shipped[m] for m in got)
    assert got["random"] == got["athena"]  # the target compares them at the same rho


def test_a_users_dataset_is_not_retrained_at_the_simulators_ratios(tmp_path) -> None:
    from athena_ros.cli import main

    bags = tmp_path / "bags"
    assert main(["record-sim", "--tasks", "lift_right", "lift_left", "--episodes", "2",
                 "--out", str(bags), "--seed", "5"]) == 0
    truth = tmp_path / "truth.json"
    from athena_ros.episodes.reader import list_episodes

    ids = sorted(i.episode_id for i in list_episodes(bags))
    truth.write_text("{" + ", ".join(f'"{e}": "{"bad" if k % 2 else "ok"}"'
                                     for k, e in enumerate(ids)) + "}")
    s = quality.settings(_args(tmp_path, argv=["--dataset", str(bags), "--truth", str(truth),
                                               "--harmful", "bad"]))
    assert "method_rho" not in s and s["rhos"] == [0.5] and s["harmful"] == ["bad"]
