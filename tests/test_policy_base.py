"""Pretrained bases: ``athena-ros pretrain`` rebuilds a tiny recipe's base bit for bit,
``train --init`` starts from exactly its weights, and checkpoints record their lineage."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from athena_ros.cli import main
from athena_ros.policy.base import BaseError, build_base, cached, load_recipe, resolve_init
from athena_ros.policy.checkpoint import read_config

TINY = {
    "name": "tiny",
    "corpus": {"tasks": ["lift_right"], "episodes_per_task": 2, "seed": 901},
    "vocabulary": ["lift_left", "lift_right"],
    "policy": {"preset": "tiny", "obs": "state"},
    "train": {"steps": 12, "batch_size": 16, "seed": 3, "warmup_steps": 2},
}


def _recipe(tmp_path: Path, **changes) -> Path:
    path = tmp_path / f"recipe{len(list(tmp_path.glob('recipe*')))}.yaml"
    path.write_text(yaml.safe_dump({**TINY, **changes}))
    return path


def _state(directory: Path) -> dict[str, torch.Tensor]:
    return torch.load(directory / "weights.pt", map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bases")
    return build_base(load_recipe(_recipe(root)), root / "cache", progress=False).path


def test_pretrain_rebuilds_the_same_bytes_in_another_process(base: Path, tmp_path: Path) -> None:
    recipe = _recipe(tmp_path)
    assert load_recipe(recipe).key() == base.name  # the key is the recipe's content
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "athena_ros.cli", "pretrain", "--recipe",
                           str(recipe), "--cache-dir", str(tmp_path / "other"), "--no-progress"],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    printed = json.loads(proc.stdout[proc.stdout.index("{"):])
    assert printed["built"] and printed["key"] == base.name
    again = Path(printed["base"])
    assert (again / "weights.pt").read_bytes() == (base / "weights.pt").read_bytes()
    a, b = _state(base), _state(again)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    info = json.loads((base / "base.json").read_text())
    assert info["sha256"] == printed["sha256"] and info["episodes"] == 2
    assert read_config(base)["base"]["id"] == base.name
    assert (again / "pretrain.yaml").read_text() == recipe.read_text()  # its recipe beside it


def test_a_cached_base_is_reused_and_a_changed_recipe_is_a_new_key(base: Path,
                                                                   tmp_path: Path) -> None:
    recipe = load_recipe(_recipe(tmp_path))
    hit = cached(recipe, base.parent)
    assert hit is not None and hit.path == base and not hit.built
    assert build_base(recipe, base.parent, progress=False).built is False
    renamed = load_recipe(_recipe(tmp_path, name="other name"))
    assert renamed.key() == base.name  # the name is a label, not content
    longer = load_recipe(_recipe(tmp_path, train={**TINY["train"], "steps": 13}))
    more = load_recipe(_recipe(tmp_path, corpus={**TINY["corpus"], "episodes_per_task": 3}))
    assert len({base.name, longer.key(), more.key()}) == 3
    assert cached(longer, base.parent) is None


def test_a_bad_recipe_is_refused_naming_its_file(tmp_path: Path) -> None:
    bad = _recipe(tmp_path, corpus={**TINY["corpus"], "tasks": ["no_such_task"]})
    with pytest.raises(BaseError, match="no_such_task"):
        load_recipe(bad)
    typo = _recipe(tmp_path, trian={})
    with pytest.raises(BaseError, match=f"{typo.name}.*trian"):
        load_recipe(typo)


def _train(tmp_path: Path, bags: Path, out: Path, init: str, steps: int) -> int:
    return main(["train", "--bags", str(bags), "--out", str(out), "--init", init,
                 "--steps", str(steps), "--batch-size", "8", "--no-progress"])


@pytest.fixture(scope="module")
def corpus(base: Path) -> Path:
    (path,) = (base.parent / "corpora").iterdir()
    return path


def test_init_loads_exactly_the_base_weights_and_records_lineage(base: Path, corpus: Path,
                                                                 tmp_path: Path) -> None:
    copy = tmp_path / "zero"
    assert _train(tmp_path, corpus, copy, str(base), 0) == 0
    a, b = _state(base), _state(copy)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert read_config(copy)["lineage"]["base"] == base.name
    assert read_config(copy)["lineage"]["steps_from_base"] == 0

    tuned = tmp_path / "tuned"
    assert _train(tmp_path, corpus, tuned, str(base), 5) == 0
    lineage = read_config(tuned)["lineage"]
    assert lineage["base"] == base.name and lineage["steps_from_base"] == 5
    assert lineage["init"]["path"] == str(base.resolve())
    assert not all(torch.equal(v, _state(tuned)[k]) for k, v in a.items())  # it trained
    assert read_config(tuned)["policy"] == read_config(base)["policy"]  # the base's policy

    chained = tmp_path / "chained"  # a fine-tune of the fine-tune keeps counting
    assert _train(tmp_path, corpus, chained, str(tuned), 4) == 0
    assert read_config(chained)["lineage"] == {
        **read_config(chained)["lineage"], "base": base.name, "steps_from_base": 9}

    scratch = tmp_path / "scratch"
    assert main(["train", "--bags", str(corpus), "--out", str(scratch), "--preset", "tiny",
                 "--steps", "2", "--batch-size", "8", "--no-progress"]) == 0
    assert read_config(scratch)["lineage"] == {"base": None, "steps_from_base": None,
                                               "init": "scratch"}


def test_init_resolves_keys_and_refuses_what_is_not_a_checkpoint(base: Path,
                                                                 tmp_path: Path) -> None:
    assert resolve_init("scratch") is None
    assert resolve_init(base.name, base.parent) == base
    with pytest.raises(BaseError, match="not scratch, base"):
        resolve_init(str(tmp_path / "nothing"), base.parent)


def test_fine_tuning_on_a_task_outside_the_vocabulary_is_refused(base: Path, corpus: Path,
                                                                 tmp_path: Path,
                                                                 capsys) -> None:
    narrow = build_base(load_recipe(_recipe(tmp_path, vocabulary=["lift_right"],
                                            train={**TINY["train"], "steps": 1})),
                        tmp_path / "cache", progress=False).path
    from athena_ros.episodes import load_episodes
    from athena_ros.policy.config import PolicyConfig, TrainConfig
    from athena_ros.policy.train import train_policy

    episodes, _ = load_episodes(corpus, kind="demo")
    renamed = [dataclasses.replace(e, task="lift_left") for e in episodes[:1]]
    with pytest.raises(ValueError, match="lift_left.*not in the vocabulary"):
        train_policy(renamed, tmp_path / "out", PolicyConfig(tasks=("x",)), TrainConfig(steps=1),
                     progress=False, init=narrow)


SIM_RECIPE = """kind: pretrain
seed: 3
episodes_per_task: 1
only_successful: false
harmful: []
tasks:
  lift_left_centre: {clean: 1.0}
defect_params: {}
"""


def test_a_simulator_recipe_is_a_corpus_and_its_content_is_in_the_key(tmp_path: Path) -> None:
    sim = tmp_path / "corpus.yaml"
    sim.write_text(SIM_RECIPE)
    recipe = _recipe(tmp_path, corpus={"recipe": str(sim)}, vocabulary=["lift_left_centre"])
    built = build_base(load_recipe(recipe), tmp_path / "cache", progress=False)
    assert built.info["episodes"] == 1
    (corpus,) = (tmp_path / "cache" / "corpora").iterdir()
    assert [p.name for p in corpus.iterdir() if p.is_dir()] == ["demo-lift_left_centre-0000"]
    sim.write_text(SIM_RECIPE.replace("seed: 3", "seed: 4"))  # another corpus, another base
    assert load_recipe(recipe).key() != built.key
    with pytest.raises(BaseError, match="no other keys"):
        load_recipe(_recipe(tmp_path, corpus={"recipe": str(sim), "seed": 1}))


def test_fine_tuning_observes_what_the_base_observes(base: Path, corpus: Path, tmp_path: Path,
                                                     capsys) -> None:
    out = tmp_path / "other_obs"
    assert main(["train", "--bags", str(corpus), "--out", str(out), "--init", str(base),
                 "--obs", "proprio", "--steps", "1", "--no-progress"]) == 2
    assert "is not what" in capsys.readouterr().out and not out.exists()
    assert main(["train", "--bags", str(corpus), "--out", str(out), "--init", str(base),
                 "--obs", "state", "--steps", "1", "--batch-size", "4", "--no-progress"]) == 0


def test_the_default_base_keeps_its_key():
    """The shipped recipe's key is the one RESULTS.md's regime runs used. Any input it digests
    (config/pretrain.yaml, config/sim_tasks.yaml, the policy and train defaults, the torch
    version) changes it, and then every user's first `make demo` rebuilds the base (about 17
    minutes on 2 cores): change those deliberately, and this key with them."""
    import torch

    from athena_ros.policy.base import load_recipe

    if torch.__version__.split("+")[0] != "2.13.0":
        pytest.skip(f"the key digests the torch version; shipped for 2.13.0, not "
                    f"{torch.__version__}")
    assert load_recipe().key() == "6c364fb04fb84e8a"
