"""Pretrained multitask bases: built from a recipe, content-keyed, cached, reproducible.

A recipe (``config/pretrain.yaml``) names the pretraining corpus and the policy and optimizer
settings. The corpus is a simulator recipe (``corpus: {recipe: sim_pretrain.yaml}``,
:mod:`athena_ros.sim.recipes`: clean demos of task variants the benchmark pool does not hold),
or spelled inline (``tasks``, ``episodes_per_task``, the plan ``seed``, ``mix``). Its base is the
checkpoint directory ``<cache>/<key>``, where ``key`` hashes the resolved recipe, the policy
and training configs it implies, the simulator's task config, the torch version and
:data:`BASE_VERSION` (bumped when code changes what a recipe builds): a changed input is a
new base, never a stale one. The build runs on one torch thread with fixed seeds, so two builds
of one recipe write identical ``weights.pt`` bytes (:func:`build_base`; ``base.json`` beside it
holds the recipe, the SHA-256 and what the build cost).

The corpus shares no task instance with a benchmark pool: the simulator's pretraining recipe
holds other task variants (tests/test_sim_tasks_many.py); an inline corpus's episode seeds come
from its own plan seed (``athena_ros.sim.dataset.plan_dataset``: ``1_000_000 + 10_000 * seed
+ i``).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

log = logging.getLogger(__name__)

BASE_VERSION = 1
RECIPE_NAME = "pretrain.yaml"
BASE_JSON = "base.json"
#: What a first build of the default recipe cost, measured from an empty cache: 421 s of CPU
#: (the 1000-demo corpus recorded, 288 MB, then 6000 steps on one thread), 17.6 min wall on 2
#: cores beside four other jobs (`athena-ros pretrain --cache-dir EMPTY`, 2026-12-24); with the
#: corpus already recorded 288 s of CPU.
FIRST_BUILD_COST = "about 7 CPU-minutes and 300 MB; 18 min on a busy 2-core machine"
_CORPUS_KEYS = {"tasks", "episodes_per_task", "seed", "mix"}  # an inline corpus; or "recipe"
_RECIPE_KEYS = {"name", "corpus", "vocabulary", "policy", "train"}


class BaseError(RuntimeError):
    """A recipe or base that cannot be used; the message names the file."""


def default_cache_dir() -> Path:
    """``$ATHENA_ROS_CACHE/bases``, else ``~/.cache/athena_ros/bases``."""
    root = os.environ.get("ATHENA_ROS_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "athena_ros") / "bases"


def default_recipe_path() -> Path:
    """config/pretrain.yaml of the source tree, else of the installed share directory."""
    from athena_ros.sim.dataset import default_config_path

    return Path(default_config_path(RECIPE_NAME))


@dataclass(frozen=True)
class Recipe:
    """A resolved pretraining recipe and where it was read from."""

    data: dict[str, Any]
    path: Path | None = None

    @property
    def corpus(self) -> dict[str, Any]:
        return self.data["corpus"]

    def policy_config(self) -> Any:
        """The base's :class:`PolicyConfig`: the preset (and overrides), the observation, the
        whole vocabulary (fine-tuning on any of its tasks)."""
        from athena_ros.episodes.mapping import ATHENA
        from athena_ros.episodes.observation import ObservationSpec
        from athena_ros.policy.config import PRESETS, PolicyConfig

        policy = dict(self.data["policy"])
        preset, obs = policy.pop("preset", "small"), policy.pop("obs", "state")
        spec = ObservationSpec.parse(obs, ATHENA.cameras, True, (24, 32))
        return PolicyConfig(**{**PRESETS[preset], **policy}, observation=spec,
                            tasks=tuple(self.data["vocabulary"]))

    def train_config(self) -> Any:
        """The base's :class:`TrainConfig` (one torch thread: bit-for-bit reproducible)."""
        from athena_ros.policy.config import TrainConfig

        return TrainConfig(**{**self.data["train"], "threads": 1})

    def key(self) -> str:
        """The content key: the first 16 hex digits of SHA-256 over everything the base's
        bytes depend on."""
        import torch

        from athena_ros.sim.dataset import default_config_path

        content = {
            "version": BASE_VERSION,
            "recipe": {k: v for k, v in self.data.items() if k != "name"},
            "policy": self.policy_config().to_dict(),
            "train": self.train_config().to_dict(),
            "sim_config": _file_digest(Path(default_config_path())),
            "torch": torch.__version__.split("+")[0],
        }
        text = json.dumps(content, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_recipe(path: Path | str | None = None) -> Recipe:
    """Read and resolve a recipe (None: the default); unknown keys or tasks raise BaseError."""
    path = Path(path) if path is not None else default_recipe_path()
    try:
        data = yaml.safe_load(path.read_text(encoding="utf8")) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise BaseError(f"{path}: cannot read the recipe: {exc}") from exc
    try:
        return Recipe(resolve(data), path)
    except (KeyError, TypeError, ValueError) as exc:
        raise BaseError(f"{path}: {exc}") from exc


def _resolve_corpus(corpus: dict[str, Any]) -> dict[str, Any]:
    """An inline corpus with its defaults, or a simulator recipe's: its name, content digest
    (a changed recipe is a new base) and what it plans."""
    if "recipe" in corpus:
        from athena_ros.sim import recipes

        if unknown := set(corpus) - {"recipe"}:
            raise ValueError(f"a corpus recipe takes no other keys, got {sorted(unknown)}")
        sim = recipes.load_recipe(str(corpus["recipe"]))
        return {"recipe": str(corpus["recipe"]), "digest": _file_digest(Path(sim.path)),
                "tasks": sim.tasks, "episodes_per_task": sim.episodes_per_task,
                "seed": sim.seed}
    if unknown := set(corpus) - _CORPUS_KEYS:
        raise ValueError(f"unknown corpus keys {sorted(unknown)}")
    return {"mix": "clean", **corpus, "tasks": list(corpus["tasks"]),
            "episodes_per_task": int(corpus["episodes_per_task"]), "seed": int(corpus["seed"])}


def resolve(data: dict[str, Any]) -> dict[str, Any]:
    """The recipe with its defaults filled in and checked."""
    from athena_ros.sim.tasks import TASKS

    if unknown := set(data) - _RECIPE_KEYS:
        raise ValueError(f"unknown recipe keys {sorted(unknown)}")
    corpus = _resolve_corpus(dict(data["corpus"]))
    vocabulary = list(data.get("vocabulary") or sorted(TASKS))
    if unknown := [t for t in {*corpus["tasks"], *vocabulary} if t not in TASKS]:
        raise ValueError(f"unknown task(s) {sorted(unknown)}; known: {sorted(TASKS)}")
    if missing := [t for t in corpus["tasks"] if t not in vocabulary]:
        raise ValueError(f"corpus task(s) {missing} not in the vocabulary")
    if corpus["episodes_per_task"] < 1:
        raise ValueError("corpus.episodes_per_task must be >= 1")
    out = {"name": str(data.get("name", "base")), "corpus": corpus, "vocabulary": vocabulary,
           "policy": dict(data.get("policy") or {}), "train": dict(data.get("train") or {})}
    recipe = Recipe(out)
    recipe.policy_config()  # unknown keys or bad values raise here, not during the build
    recipe.train_config()
    return out


@dataclass(frozen=True)
class Base:
    """A built base: its directory (a checkpoint), key, and whether this call built it."""

    path: Path
    key: str
    built: bool
    info: dict[str, Any]


def cached(recipe: Recipe, cache_dir: Path | None = None) -> Base | None:
    """The recipe's base when it is in the cache, else None."""
    path = Path(cache_dir or default_cache_dir()) / recipe.key()
    if not (path / BASE_JSON).exists():
        return None
    return Base(path, path.name, False, json.loads((path / BASE_JSON).read_text()))


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive lock on ``path`` (two builders of one key build it once)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def corpus_episodes(recipe: Recipe, root: Path) -> list:
    """The corpus's episodes, recorded as bags under ``root/<corpus key>`` on first use."""
    from athena_ros.episodes import load_episodes
    from athena_ros.episodes.facts import KIND_DEMO
    from athena_ros.sim.record import record_dataset, record_recipe

    c = recipe.corpus
    text = json.dumps({"version": BASE_VERSION, **c}, sort_keys=True)
    out = root / hashlib.sha256(text.encode()).hexdigest()[:16]
    if "recipe" in c:
        record_recipe(out, c["recipe"])
    else:
        record_dataset(out, c["tasks"], c["episodes_per_task"],
                       mix=None if c["mix"] == "clean" else c["mix"], seed=c["seed"])
    episodes, bad = load_episodes(out, kind=KIND_DEMO, spec=recipe.policy_config().observation)
    if bad:
        raise BaseError(f"{out}: unreadable corpus episodes {[b.error for b in bad][:3]}")
    return sorted(episodes, key=lambda e: e.episode_id)


def build_base(recipe: Recipe, cache_dir: Path | None = None, rebuild: bool = False,
               progress: bool = True) -> Base:
    """The recipe's base: from the cache, else built (corpus, then training) into it.

    The build goes to ``.<key>.partial`` and is renamed into place when complete, so the cache
    never holds half a base."""
    from athena_ros.policy.checkpoint import TRAIN_STATE, weights_digest
    from athena_ros.policy.train import train_policy

    cache_dir = Path(cache_dir or default_cache_dir())
    key = recipe.key()
    with _locked(cache_dir / f".{key}.lock"):
        if not rebuild and (hit := cached(recipe, cache_dir)) is not None:
            log.info("base %s is cached at %s", key, hit.path)
            return hit
        c = recipe.corpus
        log.warning("building base %s from %s: %d clean demos of %d tasks, %d steps on one torch "
                    "thread (a first build takes tens of minutes; later runs reuse it)", key,
                    recipe.path, c["episodes_per_task"] * len(c["tasks"]), len(c["tasks"]),
                    recipe.train_config().steps)
        t0, c0 = time.monotonic(), time.process_time()
        episodes = corpus_episodes(recipe, cache_dir / "corpora")
        corpus_s = time.monotonic() - t0
        tmp = cache_dir / f".{key}.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        train_policy(episodes, tmp, recipe.policy_config(), recipe.train_config(),
                     progress=progress, meta={"base": {"id": key, "recipe": recipe.data}})
        (tmp / TRAIN_STATE).unlink()  # a fine-tune starts a fresh optimizer
        info = {"id": key, "recipe": recipe.data,
                "recipe_file": str(recipe.path) if recipe.path else None,
                "sha256": weights_digest(tmp), "episodes": len(episodes),
                "corpus_seconds": round(corpus_s, 1),
                "build_seconds": round(time.monotonic() - t0, 1),
                "build_cpu_seconds": round(time.process_time() - c0, 1)}
        (tmp / BASE_JSON).write_text(json.dumps(info, indent=2, sort_keys=True))
        if recipe.path is not None:
            shutil.copyfile(recipe.path, tmp / RECIPE_NAME)
        shutil.rmtree(cache_dir / key, ignore_errors=True)
        os.replace(tmp, cache_dir / key)
        log.warning("built base %s in %.0f s (%.0f s recording the corpus); cached at %s", key,
                    info["build_seconds"], corpus_s, cache_dir / key)
        return Base(cache_dir / key, key, True, info)


def resolve_init(init: str, cache_dir: Path | None = None, progress: bool = True,
                 say: Callable[[str], None] | None = None) -> Path | None:
    """The checkpoint directory training starts from, for a ``TrainRequest.init``: None for
    ``scratch``; the default recipe's base for ``base`` and a recipe's for ``*.yaml`` (built
    first when not cached: the log, and ``say`` when given, says so and what it cost); a base
    key of the cache; else a checkpoint directory."""
    from athena_ros.policy.request import BASE, SCRATCH

    if init == SCRATCH:
        return None
    if init == BASE or init.endswith((".yaml", ".yml")):
        recipe = load_recipe(None if init == BASE else init)
        if say is not None and cached(recipe, cache_dir) is None:
            say(f"base {recipe.key()} of {recipe.path} is not cached: building it first "
                f"({FIRST_BUILD_COST}); later runs reuse it")
        built = build_base(recipe, cache_dir, progress=progress)
        if say is not None and built.built:
            say(f"built base {built.key} in {built.info['build_seconds']:.0f} s at {built.path}")
        return built.path
    path = Path(init)
    if not path.is_dir() and (Path(cache_dir or default_cache_dir()) / init).is_dir():
        path = Path(cache_dir or default_cache_dir()) / init
    if not (path / "weights.pt").exists():
        raise BaseError(f"init {init!r}: not scratch, base, a recipe YAML, a cached base key or "
                        "a checkpoint directory (no weights.pt)")
    return path
