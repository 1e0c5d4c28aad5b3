"""One curation job over a dataset of episode bags: the core that the curator node and
``athena-ros curate`` share.

Demos and labeled rollouts are read from ``<bags>``; ``athena`` (MII, Prop. 4.1) and
``global`` (Eq. 2, no MII) score demos with the influence engine against the rollouts' labels
(weighted by ``mii.returns``: the paper's R = +1 success, -1 failure, or a documented
variant); ``cupid`` is CUPID-style per-task influence (own task's rollouts only, no rank
normalization, R = +-1, the rollouts' loss on their executed chunks as test quantity);
``demo_score`` is Demo-SCORE's rollout-state classifier (``curation.demo_score``); ``random``,
``oracle``, ``tss`` and ``distillation`` are the App. B.3 baselines on the demos' actions. The
top ``(1 - ratio)`` demos are kept.

One bad episode never aborts a job: an episode that cannot be read or scored is listed in
``skipped`` with its path and the reason (``curation.usable``), and the job fails only when too
little is left. Features are cached under the report directory (``<bags>_report/features``
unless told otherwise), keyed by each episode's content, so a changed episode is featurized
again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from athena_ros.curation import baselines
from athena_ros.curation.select import select
from athena_ros.curation.usable import CurationError, enough_rollouts, observable, usable
from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.mapping import ATHENA, TopicMapping
from athena_ros.episodes.observation import ObservationSpec, camera_name, spec_mismatch
from athena_ros.episodes.reader import Episode, load_episodes
from athena_ros.influence.config import InfluenceConfig
from athena_ros.influence.distributed import LOCAL, Reducer

log = logging.getLogger(__name__)

INFLUENCE_METHODS = {"athena": "mii", "global": "global", "cupid": "local"}
ROLLOUT_METHODS = (*INFLUENCE_METHODS, "demo_score")  # need a checkpoint's labeled rollouts
METHODS = ("athena", "global", "cupid", "demo_score", "random", "oracle", "tss", "distillation")


@dataclass
class DemoResult:
    episode_id: str
    task: str
    score: float
    kept: bool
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

    @property
    def kept_ids(self) -> list[str]:
        return [d.episode_id for d in self.demos if d.kept]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CurationOutcome:
        return cls(**{**data, "demos": [DemoResult(**d) for d in data["demos"]]})


def checkpoint_id(checkpoint: Path) -> str:
    """Content hash of a checkpoint (first 16 hex digits of SHA-256): of ``weights.pt`` in our
    checkpoint directories; of the file itself, or of every file of a directory without
    ``weights.pt`` (names and bytes, sorted), for a plug-in's checkpoint."""
    checkpoint = Path(checkpoint)
    weights = checkpoint / "weights.pt"
    try:
        if checkpoint.is_file():
            return hashlib.sha256(checkpoint.read_bytes()).hexdigest()[:16]
        if checkpoint.is_dir() and not weights.exists():
            digest = hashlib.sha256()
            for f in sorted(p for p in checkpoint.rglob("*") if p.is_file()):
                digest.update(str(f.relative_to(checkpoint)).encode() + b"\0")
                digest.update(hashlib.sha256(f.read_bytes()).digest())
            return digest.hexdigest()[:16]
        return hashlib.sha256(weights.read_bytes()).hexdigest()[:16]
    except OSError as exc:
        raise CurationError(
            f"checkpoint {checkpoint}: cannot read {weights} ({exc.strerror}); train one with "
            "`athena-ros train --bags DIR --out CKPT`"
        ) from None


def checkpoint_spec(checkpoint: Path, mapping: TopicMapping) -> ObservationSpec:
    """The checkpoint's observation spec, refused (both specs printed) when ``mapping``
    cannot provide it: a camera or the object pose it does not map."""
    from athena_ros.policy.checkpoint import CheckpointError, read_spec

    checkpoint_id(checkpoint)  # a missing checkpoint is named with the way to train one
    try:
        spec = read_spec(checkpoint)
    except CheckpointError as exc:
        raise CurationError(f"checkpoint {checkpoint}: {exc}") from None
    cameras = tuple(c for c in spec.cameras if c in {camera_name(t) for t in mapping.cameras})
    provided = dataclasses.replace(
        spec, cameras=cameras, object_pose=spec.object_pose and bool(mapping.object_pose))
    if not provided.same_inputs(spec):
        raise CurationError(spec_mismatch(spec, provided, f"checkpoint {checkpoint}") +
                            f" (mapping {mapping.name})")
    return spec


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
    if method in INFLUENCE_METHODS and checkpoint is not None and not adapter:
        spec = checkpoint_spec(Path(checkpoint), mapping)  # ours; a plug-in reads its own
    try:
        episodes, bad = loaded or load_episodes(bags, mapping=mapping, task=task, spec=spec)
    except EpisodeError as exc:
        raise CurationError(str(exc)) from None
    skipped = [str(b.error) for b in bad]
    for reason in skipped:
        log.warning("skipping %s", reason)
    warnings = [w for e in episodes for w in e.warnings]
    demos = [e for e in episodes if e.kind == F.KIND_DEMO]
    if exclude_flagged:
        skipped += [f"{d.path}: flagged ({d.flagged})" for d in demos if d.flagged]
        demos = [d for d in demos if not d.flagged]
    if not demos:
        raise CurationError(
            f"{bags}: no readable demo episodes ({len(episodes)} episodes, {len(bad)} unreadable"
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
    demos = [d for d in demos if d.task]
    if method in ROLLOUT_METHODS:
        if checkpoint is None and method in INFLUENCE_METHODS:
            raise CurationError(f"method {method} needs --checkpoint (a policy checkpoint dir)")
        ckpt_id = checkpoint_id(Path(checkpoint)) if checkpoint else ""
        rollouts = [e for e in episodes if e.kind == F.KIND_ROLLOUT]
        labeled = [e for e in rollouts if e.success is not None]
        log.info("%d of %d rollouts are labeled", len(labeled), len(rollouts))
        enough_rollouts(bags, labeled, rollouts, min_rollouts)
        featurized = 0
        if method == "demo_score":
            demos, labeled = observable(demos, skipped), observable(labeled, skipped)
        else:
            model, demos, labeled = _adapter(Path(checkpoint), demos, labeled, cfg, adapter,
                                             skipped)
        if not demos:
            raise CurationError(f"{bags}: no usable demos left: {'; '.join(skipped[-3:])}")
        enough_rollouts(bags, labeled, rollouts, min_rollouts, skipped)
        if method == "demo_score":
            scores = _demo_score(demos, labeled, cfg)
        else:
            scores, demos, labeled, featurized = _influence_scores(
                model, Path(checkpoint), demos, labeled, method, cfg, skipped, min_rollouts,
                reducer)
    else:
        ckpt_id = checkpoint_id(Path(checkpoint)) if checkpoint else ""
        labeled, featurized = [], 0
        scores = _baseline_scores(demos, method, cfg)
    ids = [d.episode_id for d in demos]
    tasks = [d.task for d in demos]
    flags = [d.flagged or "" for d in demos]
    selection = select(ids, scores, tasks, ratio)
    kept = set(selection.kept)
    outcome = CurationOutcome(
        dataset=bags.name,
        method=method,
        ratio=float(ratio),
        checkpoint_id=ckpt_id,
        demos=[
            DemoResult(i, t, float(s), i in kept, f)
            for i, t, s, f in zip(ids, tasks, scores, flags, strict=True)
        ],
        tasks={
            t: {"total": selection.per_task_total[t], "kept": selection.per_task_kept[t]}
            for t in selection.per_task_total
        },
        rollouts_used=len(labeled),
        seconds=time.monotonic() - t0,
        skipped=skipped,
        warnings=warnings,
        featurized=featurized,
    )
    log.info(
        "%s at ratio %.2f kept %d of %d demos (%s) in %.1f s",
        method, ratio, len(kept), len(ids),
        ", ".join(f"{t} {c['kept']}/{c['total']}" for t, c in outcome.tasks.items()),
        outcome.seconds,
    )
    return outcome


def _influence_scores(
    adapter: Any, checkpoint: Path, demos: list[Episode], rollouts: list[Episode], method: str,
    cfg: InfluenceConfig, skipped: list[str], min_rollouts: int, reducer: Reducer = LOCAL,
) -> tuple[np.ndarray, list[Episode], list[Episode], int]:
    """Scores of the demos that could be featurized, those demos and rollouts, and how many
    episodes were featurized (not found in the feature cache)."""
    from athena_ros.influence.pipeline import compute_influence

    mii = dataclasses.replace(cfg.mii, method=INFLUENCE_METHODS[method])
    cfg = dataclasses.replace(cfg, mii=mii)
    if method == "cupid":  # CUPID's own form, whatever ATHENA's options: loss, R = +-1
        cfg = dataclasses.replace(
            cfg, featurize=dataclasses.replace(cfg.featurize, test_quantity="rollout_loss"),
            mii=dataclasses.replace(cfg.mii, returns="paper"))
    try:
        result = compute_influence(
            adapter,
            {e.episode_id: e for e in demos},
            {e.episode_id: e for e in rollouts},
            {e.episode_id: e.task for e in demos},
            {e.episode_id: e.task for e in rollouts},
            {e.episode_id: 1 if e.success else -1 for e in rollouts},
            cfg,
            checkpoint=checkpoint_id(checkpoint),
            reducer=reducer,
            min_rollouts=min_rollouts,
        )
    except ValueError as exc:  # nothing usable left after per-episode failures
        raise CurationError(f"{checkpoint}: {exc}") from None
    paths = {e.episode_id: e.path for e in demos + rollouts}
    for eid, reason in result.skipped.items():
        skipped.append(f"{paths[eid]}: {reason}")
        log.warning("skipping %s", skipped[-1])
    order = {eid: k for k, eid in enumerate(result.demo_ids)}
    used = set(result.rollout_ids)
    demos = [d for d in demos if d.episode_id in order]
    rollouts = [r for r in rollouts if r.episode_id in used]
    scores = np.array([result.scores.score[order[d.episode_id]] for d in demos])
    return scores, demos, rollouts, result.featurized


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


def _demo_score(demos: list[Episode], rollouts: list[Episode], cfg: InfluenceConfig
                ) -> np.ndarray:
    """Demo-SCORE over states ``[observation, task one-hot]`` of the labeled rollouts."""
    from athena_ros.curation.demo_score import DemoScoreSettings, demo_score

    tasks = sorted({e.task for e in demos + rollouts})

    def states(e: Episode) -> np.ndarray:
        obs = e.observations()
        onehot = np.zeros((len(obs), len(tasks)))
        onehot[:, tasks.index(e.task)] = 1.0
        return np.concatenate([obs, onehot], axis=1)

    c = cfg.curation
    settings = DemoScoreSettings(hidden=c.demo_score_hidden, epochs=c.demo_score_epochs,
                                 folds=c.demo_score_folds, lr=c.demo_score_lr,
                                 weight_decay=c.demo_score_weight_decay, seed=c.seed)
    result = demo_score([states(e) for e in rollouts], [bool(e.success) for e in rollouts],
                        [states(d) for d in demos], settings)
    if result.epochs == 0:
        log.warning("demo_score: the rollouts are all %s; every demo scores the same",
                    "successes" if rollouts[0].success else "failures")
    else:
        log.info("demo_score: classifier trained for %d epochs (chosen by %d-fold CV)",
                 result.epochs, c.demo_score_folds)
    return result.scores


def _baseline_scores(demos: list[Episode], method: str, cfg: InfluenceConfig) -> np.ndarray:
    actions = [d.actions for d in demos]
    c = cfg.curation
    if method == "random":
        return baselines.random_scores(len(demos), c.seed)
    if method == "oracle":
        return baselines.oracle_scores(actions)
    if method == "tss":
        return baselines.tss_scores(actions, c.tss_gamma, c.tss_aggregate)
    return baselines.distillation_scores(actions, [d.task for d in demos], c.resample_length)


def write_report(outcome: CurationOutcome, out_dir: Path | str) -> dict[str, Path]:
    """``curation_<method>.json`` plus PNG plots of scores per task and demos kept per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"curation_{outcome.method}"
    paths = {"json": out_dir / f"{stem}.json"}
    paths["json"].write_text(json.dumps(outcome.to_dict(), indent=2), encoding="utf8")

    tasks = sorted(outcome.tasks)
    fig, ax = plt.subplots(figsize=(max(4, 1.6 * len(tasks)), 3.5))
    for k, task in enumerate(tasks):
        rows = [d for d in outcome.demos if d.task == task]
        jitter = np.linspace(-0.2, 0.2, max(len(rows), 1))
        for x, d in zip(jitter, rows, strict=False):
            ax.scatter(k + x, d.score, c="tab:green" if d.kept else "tab:red", s=14)
    ax.set_xticks(range(len(tasks)), tasks, rotation=20)
    ax.set_ylabel(f"{outcome.method} score")
    ax.set_title(f"{outcome.dataset}: scores per task (green kept, red removed)")
    fig.tight_layout()
    paths["scores_png"] = out_dir / f"{stem}_scores.png"
    fig.savefig(paths["scores_png"], dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(max(4, 1.6 * len(tasks)), 3.0))
    totals = [outcome.tasks[t]["total"] for t in tasks]
    kept = [outcome.tasks[t]["kept"] for t in tasks]
    ax.bar(tasks, totals, color="lightgray", label="total")
    ax.bar(tasks, kept, color="tab:blue", label="kept")
    ax.set_ylabel("demos")
    ax.set_title(f"demos kept per task ({outcome.method}, ratio {outcome.ratio:g})")
    ax.legend()
    fig.tight_layout()
    paths["kept_png"] = out_dir / f"{stem}_kept.png"
    fig.savefig(paths["kept_png"], dpi=100)
    plt.close(fig)
    return paths
