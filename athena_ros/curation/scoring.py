"""What a curation method's scorer receives and returns, and the pieces the methods share:
the labeled rollouts, the policy (ours or a plug-in's adapter) and influence scores.

A scorer (:attr:`athena_ros.curation.methods.registry.Method.score`) takes one
:class:`ScoringInput` and returns :class:`Scored`: a score per demo (higher is kept first)
for the demos it could score, the rollouts it used and how many episodes it featurized. An
episode it cannot use is appended to ``skipped`` with its path and the reason; too little left
is a :class:`CurationError`.

Influence (:func:`influence_scorer`): Eq. 2's performance influence ``S[j, i]`` of rollout j on
demo i at the checkpoint, weighted by the rollouts' returns (``mii.returns``) and combined per
``mii.method``: ``mii`` (Prop. 4.1, Alg. 1), ``global`` (Eq. 2 summed, no MII) or ``local``
(CUPID-style: own task's rollouts, the rollouts' loss on their executed chunks, R = +-1).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.curation.checkpoints import checkpoint_id
from athena_ros.curation.usable import CurationError, enough_rollouts, usable
from athena_ros.episodes import facts as F
from athena_ros.episodes.reader import Episode
from athena_ros.influence.config import InfluenceConfig
from athena_ros.influence.distributed import LOCAL, Reducer
from athena_ros.influence.timesteps import Timesteps

log = logging.getLogger(__name__)


@dataclass
class ScoringInput:
    """Everything a scorer may use; ``skipped`` and ``details`` are written to."""

    bags: Path
    episodes: list[Episode]  # every episode read (demos and rollouts)
    demos: list[Episode]  # the demos to score
    checkpoint: Path | None
    config: InfluenceConfig
    adapter: str | None = None  # a plug-in (influence.plugins), None: our policy
    skipped: list[str] = field(default_factory=list)
    min_rollouts: int = 2
    reducer: Reducer = LOCAL
    # what the report shows beside the scores: "components" (MII terms), "timings", "adapter",
    # "coverage" (influence.coverage)
    details: dict[str, Any] = field(default_factory=dict)
    plugin: Any = None  # the plug-in's adapter when loaded before reading (job.preload_plugin)

    @property
    def actions(self) -> list[np.ndarray]:
        return [d.actions for d in self.demos]

    @property
    def tasks(self) -> list[str]:
        return [d.task for d in self.demos]


@dataclass
class Scored:
    scores: np.ndarray  # one per demo of ``demos``
    demos: list[Episode]
    rollouts: list[Episode] = field(default_factory=list)  # the labeled rollouts used
    featurized: int = 0  # episodes featurized by this job (others came from the cache)
    # Influence scorers: every scored demo's per-timestep local and cross contributions
    # (influence.timesteps; the checkpoint's own, not an ensemble's) and the mii.method
    # that combined them (curation.segment.frame_utility's rule); None for other methods.
    timesteps: Timesteps | None = None
    frame_rule: str = ""


def demo_scorer(score: Callable[[ScoringInput], np.ndarray]) -> Callable[[ScoringInput], Scored]:
    """A scorer of the demos alone (no checkpoint, no rollouts) from ``score(inp)``."""
    def scorer(inp: ScoringInput) -> Scored:
        return Scored(np.asarray(score(inp), dtype=np.float64), inp.demos)

    return scorer


def labeled_rollouts(inp: ScoringInput) -> list[Episode]:
    """The labeled rollouts of the dataset; refused when fewer than ``min_rollouts``."""
    rollouts = [e for e in inp.episodes if e.kind == F.KIND_ROLLOUT]
    labeled = [e for e in rollouts if e.success is not None]
    log.info("%d of %d rollouts are labeled", len(labeled), len(rollouts))
    enough_rollouts(inp.bags, labeled, rollouts, inp.min_rollouts)
    return labeled


def policy_adapter(inp: ScoringInput, rollouts: list[Episode]
                   ) -> tuple[Any, list[Episode], list[Episode]]:
    """The plug-in's adapter for the checkpoint, or ours, with the demos and rollouts it can
    score (:func:`usable`; a plug-in's failures are skipped at featurization). The adapter's
    name goes to ``details["adapter"]``."""
    checkpoint = require_checkpoint(inp)
    if inp.adapter:
        from athena_ros.influence.plugins import PluginError, load_adapter

        try:
            model = inp.plugin or load_adapter(inp.adapter, checkpoint, inp.config)
        except PluginError as exc:
            raise CurationError(str(exc)) from None
        inp.details["adapter"] = type(model).__module__ + "." + type(model).__qualname__
        return model, inp.demos, rollouts
    from athena_ros.policy.adapter import FlowMatchingAdapter
    from athena_ros.policy.checkpoint import CheckpointError, load_policy

    try:
        policy = load_policy(checkpoint)
    except (CheckpointError, OSError) as exc:
        raise CurationError(f"checkpoint {checkpoint}: {exc}") from None
    demos = usable(policy, checkpoint, inp.demos, inp.skipped)
    rollouts = usable(policy, checkpoint, rollouts, inp.skipped)
    inp.details["adapter"] = f"{FlowMatchingAdapter.__module__}.{FlowMatchingAdapter.__name__}"
    return FlowMatchingAdapter(policy), demos, rollouts


def require_checkpoint(inp: ScoringInput) -> Path:
    if inp.checkpoint is None:
        raise CurationError("this method needs --checkpoint (a policy checkpoint dir)")
    return Path(inp.checkpoint)


def influence_scorer(mii_method: str, cupid: bool = False) -> Callable[[ScoringInput], Scored]:
    """The scorer of performance influence combined per ``mii_method`` (``mii``, ``global``
    or ``local``); ``cupid``: CUPID's own form whatever ATHENA's options (the rollouts' loss
    as test quantity, R = +-1, no checkpoint ensemble)."""
    def scorer(inp: ScoringInput) -> Scored:
        checkpoint = require_checkpoint(inp)
        model, demos, labeled = policy_adapter(inp, labeled_rollouts(inp))
        if not demos:
            raise CurationError(f"{inp.bags}: no usable demos left: "
                                f"{'; '.join(inp.skipped[-3:])}")
        rollouts = [e for e in inp.episodes if e.kind == F.KIND_ROLLOUT]
        enough_rollouts(inp.bags, labeled, rollouts, inp.min_rollouts, inp.skipped)
        cfg = inp.config
        cfg = dataclasses.replace(cfg, mii=dataclasses.replace(cfg.mii, method=mii_method))
        if cupid:
            cfg = dataclasses.replace(
                cfg, featurize=dataclasses.replace(cfg.featurize, test_quantity="rollout_loss"),
                mii=dataclasses.replace(cfg.mii, returns="paper"))
        return influence_scores(model, checkpoint, demos, labeled, cfg, inp,
                                ensemble=not cupid)

    return scorer


def influence_scores(adapter: Any, checkpoint: Path, demos: list[Episode],
                     rollouts: list[Episode], cfg: InfluenceConfig, inp: ScoringInput,
                     ensemble: bool = True) -> Scored:
    """Scores of the demos that could be featurized, with those demos and rollouts; each
    demo's MII terms (``components``: id -> local, cross, u_local, u_cross) and the stage
    ``timings`` go to ``inp.details``; with ``cfg.ensemble`` the checkpoint ensemble's mean."""
    from athena_ros.influence.pipeline import compute_influence

    def run(model: Any, ckpt: Path, demos: list[Episode], rollouts: list[Episode]) -> Any:
        try:
            return compute_influence(
                model,
                {e.episode_id: e for e in demos},
                {e.episode_id: e for e in rollouts},
                {e.episode_id: e.task for e in demos},
                {e.episode_id: e.task for e in rollouts},
                {e.episode_id: 1 if e.success else -1 for e in rollouts},
                cfg,
                checkpoint=checkpoint_id(ckpt),
                reducer=inp.reducer,
                min_rollouts=inp.min_rollouts,
            )
        except ValueError as exc:  # nothing usable left after per-episode failures
            raise CurationError(f"{ckpt}: {exc}") from None
        except OSError as exc:  # the feature store's disk (StoreFullError names the store)
            raise CurationError(str(exc)) from None

    result = run(adapter, checkpoint, demos, rollouts)
    paths = {e.episode_id: e.path for e in demos + rollouts}
    for eid, reason in result.skipped.items():
        inp.skipped.append(f"{paths[eid]}: {reason}")
        log.warning("skipping %s", inp.skipped[-1])
    order = {eid: k for k, eid in enumerate(result.demo_ids)}
    used = set(result.rollout_ids)
    demos = [d for d in demos if d.episode_id in order]
    rollouts = [r for r in rollouts if r.episode_id in used]
    scores = np.array([result.scores.score[order[d.episode_id]] for d in demos])
    terms = {k: getattr(result.scores, k) for k in ("local", "cross", "u_local", "u_cross")}
    inp.details["components"] = {d.episode_id: {k: float(v[order[d.episode_id]])
                                                for k, v in terms.items() if v is not None}
                                 for d in demos}
    inp.details["timings"] = dict(result.seconds)
    inp.details["coverage"] = result.coverage
    inp.details["chunk"] = chunk_of(adapter)
    featurized = result.featurized
    if ensemble and (cfg.ensemble.checkpoints > 1 or cfg.ensemble.policies):
        from athena_ros.curation.ensemble import checkpoint_ensemble

        scores, more = checkpoint_ensemble(scores, checkpoint, demos, rollouts, cfg, run)
        featurized += more
    return Scored(scores, demos, rollouts, featurized, result.timesteps, cfg.mii.method)


def chunk_of(adapter: Any) -> int | None:
    """The policy's action chunk in frames (the shortest episode it trains on): our policy's
    ``horizon``, a plug-in's ``chunk`` attribute, else the first axis of a flow or diffusion
    policy's ``noise_shape`` (H, action_dim); None when the adapter does not tell."""
    config = getattr(getattr(adapter, "model", None), "config", None)
    for value in (getattr(adapter, "chunk", None), getattr(config, "horizon", None)):
        if isinstance(value, int) and value > 0:
            return value
    shape = tuple(getattr(adapter, "noise_shape", ()) or ())
    return int(shape[0]) if len(shape) >= 2 and int(shape[0]) > 0 else None
