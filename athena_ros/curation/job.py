"""One curation job over a dataset of episode bags: the core that the curator node and
``athena-ros curate`` share.

Demos and labeled rollouts are read from ``<bags>``; ``athena`` (MII, Prop. 4.1) and
``global`` (Eq. 2, no MII) score demos with the influence engine against the rollouts' labels
(weighted by ``mii.returns``: the paper's R = +1 success, -1 failure, or a documented
variant); ``cupid`` is CUPID-style per-task influence (own task's rollouts only, no rank
normalization, R = +-1, the rollouts' loss on their executed chunks as test quantity);
``demo_score`` is Demo-SCORE's rollout-state classifier (``curation.demo_score``); ``random``,
``oracle``, ``tss`` and ``distillation`` are the App. B.3 baselines on the demos' actions;
``jerk`` and ``sparc`` (``curation.smoothness``) and ``outlier`` (``curation.outlier``) are the
offline scorers of the actions, ``self_influence`` (``curation.self_influence``) needs a
checkpoint but no rollouts; ``athena_outlier`` is ATHENA screened by the outlier score (a demo
low in either is removed first, ``curation.screen``). The top ``(1 - ratio)`` demos are kept.

One bad episode never aborts a job: an episode that cannot be read or scored is listed in
``skipped`` with its path and the reason (``curation.usable``), and the job fails only when too
little is left. Features are cached under the report directory (``<bags>_report/features``
unless told otherwise), keyed by each episode's content, so a changed episode is featurized
again.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.curation import baselines
from athena_ros.curation.checkpoints import checkpoint_id, checkpoint_spec
from athena_ros.curation.select import select
from athena_ros.curation.usable import CurationError, enough_rollouts, observable, usable
from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.mapping import ATHENA, TopicMapping
from athena_ros.episodes.reader import Episode, load_episodes
from athena_ros.episodes.snapshot import label_state
from athena_ros.influence.config import InfluenceConfig
from athena_ros.influence.distributed import LOCAL, Reducer

log = logging.getLogger(__name__)

#: ``athena_outlier``: ATHENA's scores screened by the action-outlier score (curation.screen)
SCREENED = "athena_outlier"
INFLUENCE_METHODS = {"athena": "mii", "global": "global", "cupid": "local", SCREENED: "mii"}
ROLLOUT_METHODS = (*INFLUENCE_METHODS, "demo_score")  # need a checkpoint's labeled rollouts
SELF_INFLUENCE = "self_influence"  # needs a checkpoint, no rollouts
CHECKPOINT_METHODS = (*INFLUENCE_METHODS, SELF_INFLUENCE)
OFFLINE_SCORERS = ("jerk", "sparc", "outlier")  # curation.smoothness, curation.outlier
METHODS = ("athena", "global", "cupid", "demo_score", "random", "oracle", "tss", "distillation",
           *OFFLINE_SCORERS, SELF_INFLUENCE, SCREENED)


@dataclass
class DemoResult:
    episode_id: str
    task: str
    score: float
    kept: bool
    components: dict[str, float] = field(default_factory=dict)  # MII terms (Prop. 4.1)
    flagged: str = ""  # why the recorder flagged it (F.flag_reason), "" when not


@dataclass
class CurationOutcome:
    """What a curation produced: the content of ``athena_msgs/CurationResult``."""

    dataset: str
    method: str
    ratio: float
    checkpoint_id: str
    demos: list[DemoResult]
    tasks: dict[str, dict[str, int]]  # task -> {"total": n, "kept": k}
    rollouts_used: int
    seconds: float = 0.0
    skipped: list[str] = field(default_factory=list)  # unusable episodes: path and reason
    warnings: list[str] = field(default_factory=list)  # e.g. values outside calibrated ranges
    featurized: int = 0  # episodes featurized by this job (the others came from the cache)
    # rollout id -> the label state this job read: label, source, facts digest (a labeler may
    # be relabeling during the job; episodes.snapshot.label_state)
    labels: dict[str, dict[str, Any]] = field(default_factory=dict)
    # What the HTML report shows beside the scores (curation.report_html).
    source: str = ""  # the dataset directory curated
    rollouts: list[dict[str, str]] = field(default_factory=list)  # id, task, label of each used
    config: dict[str, Any] = field(default_factory=dict)  # the InfluenceConfig used
    timings: dict[str, float] = field(default_factory=dict)  # stage -> seconds
    # The episodes read (for the report's plots); never serialized.
    episodes: list[Episode] = field(default_factory=list, repr=False, compare=False)

    @property
    def kept_ids(self) -> list[str]:
        return [d.episode_id for d in self.demos if d.kept]

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(dataclasses.replace(self, episodes=[]))
        del out["episodes"]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CurationOutcome:
        return cls(**{**data, "demos": [DemoResult(**d) for d in data["demos"]]})


def check_request(method: str, ratio: float) -> None:
    """Reject an unknown method or a ratio outside [0, 1) with a clear message."""
    if method not in METHODS:
        raise CurationError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if not 0.0 <= ratio < 1.0:
        raise CurationError(f"ratio (fraction of demos removed) must be in [0, 1), got {ratio}")


def report_dir(bags: Path | str) -> Path:
    """Default report directory of a dataset: ``<bags>_report`` beside it."""
    bags = Path(bags)
    return bags.parent / f"{bags.name}_report"


def feature_cache(cfg: InfluenceConfig, report: Path, cache_dir: Path | str | None) -> Path:
    """Where features are cached: ``cache_dir``, else the config's ``store.root`` (relative to
    the report directory), else ``<report>/features``; never the working directory."""
    if cache_dir is not None:
        return Path(cache_dir)
    return report / (cfg.store.root or "features")


def curate(
    bags: Path | str,
    method: str,
    ratio: float,
    checkpoint: Path | str | None = None,
    config: InfluenceConfig | None = None,
    min_rollouts: int = 2,
    mapping: TopicMapping = ATHENA,
    task: str | None = None,
    adapter: str | None = None,
    loaded: tuple[list[Episode], list[Any]] | None = None,
    exclude_flagged: bool = False,
    report: Path | str | None = None,
    cache_dir: Path | str | None = None,
    reducer: Reducer = LOCAL,
) -> CurationOutcome:
    """Score and select the demos of the dataset ``bags``.

    ``exclude_flagged`` leaves out demos the recorder flagged (lost ``/action`` messages, an
    incomplete recording); they are listed in ``skipped``.

    ``checkpoint`` (a policy checkpoint directory) and at least ``min_rollouts`` labeled
    rollouts are needed by the influence methods only. Bags recorded by other tools are read
    through ``mapping``; ``task`` names the task of bags that carry none. ``adapter`` names a
    plug-in (``package.module:factory`` or an ``athena_ros.adapters`` entry point,
    :mod:`athena_ros.influence.plugins`) that makes the influence adapter for ``checkpoint``;
    without it the checkpoint is our flow-matching policy. ``loaded``: the
    ``load_episodes(bags, ...)`` result when the caller already read it (several methods).
    Features are cached in :func:`feature_cache` of ``report`` (default :func:`report_dir`)
    and ``cache_dir``. ``reducer``: the ranks of a torchrun job (``influence.distributed``);
    every rank returns the outcome.
    """
    t0 = time.monotonic()
    check_request(method, ratio)
    bags = Path(bags)
    cfg = config or InfluenceConfig()
    cache = feature_cache(cfg, Path(report) if report else report_dir(bags), cache_dir)
    cfg = dataclasses.replace(cfg, store=dataclasses.replace(cfg.store, root=str(cache)))
    spec = None
    if method in CHECKPOINT_METHODS and checkpoint is not None and not adapter:
        spec = checkpoint_spec(Path(checkpoint), mapping)  # ours; a plug-in reads its own
    try:
        episodes, bad = loaded or load_episodes(bags, mapping=mapping, task=task, spec=spec)
    except EpisodeError as exc:
        raise CurationError(str(exc)) from None
    skipped = [str(b.error) for b in bad]
    for reason in skipped:
        log.warning("skipping %s", reason)
    demos = _demos(bags, episodes, len(bad), skipped, exclude_flagged)
    details: dict[str, Any] = {}  # MII terms and stage timings, for the HTML report
    if method in ROLLOUT_METHODS:
        if checkpoint is None and method in INFLUENCE_METHODS:
            raise CurationError(f"method {method} needs --checkpoint (a policy checkpoint dir)")
        ckpt_id = checkpoint_id(Path(checkpoint)) if checkpoint else ""
        scores, demos, labeled, featurized = _rollout_scores(
            bags, episodes, demos, method, checkpoint, cfg, adapter, skipped, min_rollouts,
            reducer, details)
    elif method == SELF_INFLUENCE:
        if checkpoint is None:
            raise CurationError(f"method {method} needs --checkpoint (a policy checkpoint dir)")
        from athena_ros.curation.self_influence import self_influence_scores

        ckpt_id, labeled = checkpoint_id(Path(checkpoint)), []
        scores, demos, featurized = self_influence_scores(Path(checkpoint), demos, cfg, adapter,
                                                          skipped)
    else:
        ckpt_id = checkpoint_id(Path(checkpoint)) if checkpoint else ""
        labeled, featurized = [], 0
        scores = _baseline_scores(demos, method, cfg)
    components = details.get("components", {})
    selection = select([d.episode_id for d in demos], scores, [d.task for d in demos], ratio)
    kept = set(selection.kept)
    outcome = CurationOutcome(
        dataset=bags.name,
        method=method,
        ratio=float(ratio),
        checkpoint_id=ckpt_id,
        demos=[DemoResult(d.episode_id, d.task, float(s), d.episode_id in kept,
                          components.get(d.episode_id, {}), d.flagged or "")
               for d, s in zip(demos, scores, strict=True)],
        tasks={t: {"total": selection.per_task_total[t], "kept": selection.per_task_kept[t]}
               for t in selection.per_task_total},
        rollouts_used=len(labeled),
        seconds=time.monotonic() - t0,
        skipped=skipped,
        warnings=[w for e in episodes for w in e.warnings],
        featurized=featurized,
        labels={e.episode_id: label_state(e.custom_data) for e in labeled},
        source=str(bags.resolve()),
        rollouts=[{"episode_id": r.episode_id, "task": r.task, "label": r.label or ""}
                  for r in labeled],
        config=dataclasses.asdict(cfg),
        timings={**details.get("timings", {}), "total": time.monotonic() - t0},
        episodes=demos,
    )
    _log_kept(outcome)
    return outcome


def _log_kept(outcome: CurationOutcome) -> None:
    log.info(
        "%s at ratio %.2f kept %d of %d demos (%s) in %.1f s",
        outcome.method, outcome.ratio, len(outcome.kept_ids), len(outcome.demos),
        ", ".join(f"{t} {c['kept']}/{c['total']}" for t, c in outcome.tasks.items()),
        outcome.seconds,
    )


def _demos(bags: Path, episodes: list[Episode], n_bad: int, skipped: list[str],
           exclude_flagged: bool) -> list[Episode]:
    """The demos to score: flagged ones left out when asked, those naming no task skipped
    (both listed in ``skipped``); refused when none is left."""
    demos = [e for e in episodes if e.kind == F.KIND_DEMO]
    if exclude_flagged:
        skipped += [f"{d.path}: flagged ({d.flagged})" for d in demos if d.flagged]
        demos = [d for d in demos if not d.flagged]
    if not demos:
        raise CurationError(
            f"{bags}: no readable demo episodes ({len(episodes)} episodes, {n_bad} unreadable"
            f"{': ' + '; '.join(skipped[:3]) if skipped else ''}); record some with "
            "`athena-ros record-sim` or the recorder node"
        )
    untasked = [d.path.name for d in demos if not d.task]
    if untasked and len(untasked) == len(demos):
        raise CurationError(
            f"{bags}: {len(untasked)} demos name no task (e.g. {untasked[0]}); bags recorded by "
            "other tools need --task TASK"
        )
    for d in (d for d in demos if not d.task):  # among demos that name theirs: a bad bag
        skipped.append(f"{d.path}: names no task (custom_data athena.task), the others do")
        log.warning("skipping %s", skipped[-1])
    return [d for d in demos if d.task]


def _rollout_scores(
    bags: Path, episodes: list[Episode], demos: list[Episode], method: str,
    checkpoint: Path | str | None, cfg: InfluenceConfig, adapter: str | None,
    skipped: list[str], min_rollouts: int, reducer: Reducer, details: dict[str, Any],
) -> tuple[np.ndarray, list[Episode], list[Episode], int]:
    """Scores of a method that needs labeled rollouts (:data:`ROLLOUT_METHODS`): the scores,
    the demos and rollouts they cover, and how many episodes were featurized; ``details``
    receives what the influence methods report beside the scores."""
    rollouts = [e for e in episodes if e.kind == F.KIND_ROLLOUT]
    labeled = [e for e in rollouts if e.success is not None]
    log.info("%d of %d rollouts are labeled", len(labeled), len(rollouts))
    enough_rollouts(bags, labeled, rollouts, min_rollouts)
    if method == "demo_score":
        demos, labeled = observable(demos, skipped), observable(labeled, skipped)
    else:
        model, demos, labeled = _adapter(Path(checkpoint), demos, labeled, cfg, adapter, skipped)
    if not demos:
        raise CurationError(f"{bags}: no usable demos left: {'; '.join(skipped[-3:])}")
    enough_rollouts(bags, labeled, rollouts, min_rollouts, skipped)
    if method == "demo_score":
        from athena_ros.curation.demo_score import episode_scores

        return episode_scores(demos, labeled, cfg.curation), demos, labeled, 0
    scores, demos, labeled, featurized = _influence_scores(
        model, Path(checkpoint), demos, labeled, method, cfg, skipped, min_rollouts, reducer,
        details)
    if method == SCREENED:
        from athena_ros.curation.screen import screened

        scores = screened(scores, demos, details)
    return scores, demos, labeled, featurized


def _influence_scores(
    adapter: Any, checkpoint: Path, demos: list[Episode], rollouts: list[Episode], method: str,
    cfg: InfluenceConfig, skipped: list[str], min_rollouts: int, reducer: Reducer = LOCAL,
    details: dict[str, Any] | None = None,
) -> tuple[np.ndarray, list[Episode], list[Episode], int]:
    """Scores of the demos that could be featurized, those demos and rollouts, and how many
    episodes were featurized (not found in the feature cache). ``details`` receives each
    demo's MII terms (``components``: id -> local, cross, u_local, u_cross) and the stage
    ``timings``."""
    from athena_ros.influence.pipeline import compute_influence

    mii = dataclasses.replace(cfg.mii, method=INFLUENCE_METHODS[method])
    cfg = dataclasses.replace(cfg, mii=mii)
    if method == "cupid":  # CUPID's own form, whatever ATHENA's options: loss, R = +-1
        cfg = dataclasses.replace(
            cfg, featurize=dataclasses.replace(cfg.featurize, test_quantity="rollout_loss"),
            mii=dataclasses.replace(cfg.mii, returns="paper"))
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
                reducer=reducer,
                min_rollouts=min_rollouts,
            )
        except ValueError as exc:  # nothing usable left after per-episode failures
            raise CurationError(f"{ckpt}: {exc}") from None
        except OSError as exc:  # the feature store's disk (StoreFullError names the store)
            raise CurationError(str(exc)) from None

    result = run(adapter, checkpoint, demos, rollouts)
    paths = {e.episode_id: e.path for e in demos + rollouts}
    for eid, reason in result.skipped.items():
        skipped.append(f"{paths[eid]}: {reason}")
        log.warning("skipping %s", skipped[-1])
    order = {eid: k for k, eid in enumerate(result.demo_ids)}
    used = set(result.rollout_ids)
    demos = [d for d in demos if d.episode_id in order]
    rollouts = [r for r in rollouts if r.episode_id in used]
    scores = np.array([result.scores.score[order[d.episode_id]] for d in demos])
    if details is not None:
        terms = {k: getattr(result.scores, k) for k in ("local", "cross", "u_local", "u_cross")}
        details["components"] = {d.episode_id: {k: float(v[order[d.episode_id]])
                                                for k, v in terms.items() if v is not None}
                                 for d in demos}
        details["timings"] = dict(result.seconds)
    featurized = result.featurized
    if (cfg.ensemble.checkpoints > 1 or cfg.ensemble.policies) and method != "cupid":
        from athena_ros.curation.ensemble import checkpoint_ensemble

        scores, more = checkpoint_ensemble(scores, checkpoint, demos, rollouts, cfg, run)
        featurized += more
    return scores, demos, rollouts, featurized


def _adapter(
    checkpoint: Path, demos: list[Episode], rollouts: list[Episode], cfg: InfluenceConfig,
    plugin: str | None, skipped: list[str],
) -> tuple[Any, list[Episode], list[Episode]]:
    """The plug-in's adapter for ``checkpoint``, or ours, with the demos and rollouts it can
    score (:func:`usable`; a plug-in's failures are skipped at featurization)."""
    if plugin:
        from athena_ros.influence.plugins import PluginError, load_adapter

        try:
            return load_adapter(plugin, checkpoint, cfg), demos, rollouts
        except PluginError as exc:
            raise CurationError(str(exc)) from None
    from athena_ros.policy.adapter import FlowMatchingAdapter
    from athena_ros.policy.checkpoint import CheckpointError, load_policy

    try:
        policy = load_policy(checkpoint)
    except (CheckpointError, OSError) as exc:
        raise CurationError(f"checkpoint {checkpoint}: {exc}") from None
    demos = usable(policy, checkpoint, demos, skipped)
    rollouts = usable(policy, checkpoint, rollouts, skipped)
    return FlowMatchingAdapter(policy), demos, rollouts


def _baseline_scores(demos: list[Episode], method: str, cfg: InfluenceConfig) -> np.ndarray:
    actions = [d.actions for d in demos]
    c = cfg.curation
    if method == "random":
        return baselines.random_scores(len(demos), c.seed)
    if method == "oracle":
        return baselines.oracle_scores(actions)
    if method == "tss":
        return baselines.tss_scores(actions, c.tss_gamma, c.tss_aggregate)
    if method in OFFLINE_SCORERS:
        from athena_ros.curation import outlier, smoothness

        score = {"jerk": smoothness.jerk_scores, "sparc": smoothness.sparc_scores,
                 "outlier": outlier.outlier_scores}[method]
        return score(actions, [d.task for d in demos])
    return baselines.distillation_scores(actions, [d.task for d in demos], c.resample_length)
