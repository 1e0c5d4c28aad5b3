"""One curation job over a dataset of episode bags: the core that the curator node and
``athena-ros curate`` share.

Demos and labeled rollouts are read from ``<bags>``; ``athena`` (MII, Prop. 4.1) and
``global`` (Eq. 2, no MII) score demos with the influence engine against the rollouts' labels
(R = +1 success, -1 failure); ``cupid`` is CUPID-style per-task influence (own task's rollouts
only, no rank normalization, the rollouts' loss on their executed chunks as test quantity);
``demo_score`` is Demo-SCORE's rollout-state classifier (``curation.demo_score``); ``random``,
``oracle``, ``tss`` and ``distillation`` are the App. B.3 baselines on the demos' actions. The
top ``(1 - ratio)`` demos are kept.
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


class CurationError(ValueError):
    """A curation request that cannot run; the message names the file and the fix."""


@dataclass
class DemoResult:
    episode_id: str
    task: str
    score: float
    kept: bool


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
    skipped: list[str] = field(default_factory=list)  # unreadable episodes, with the reason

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
    ``reducer``: the ranks of a torchrun job (``influence.distributed``); every rank returns
    the outcome.
    """
    t0 = time.monotonic()
    check_request(method, ratio)
    bags = Path(bags)
    cfg = config or InfluenceConfig()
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
    demos = [e for e in episodes if e.kind == F.KIND_DEMO]
    if exclude_flagged:
        skipped += [f"{d.path}: flagged ({d.flagged})" for d in demos if d.flagged]
        demos = [d for d in demos if not d.flagged]
    if not demos:
        raise CurationError(
            f"{bags}: no readable demo episodes ({len(episodes)} episodes, {len(bad)} unreadable);"
            " record some with `athena-ros record-sim` or the recorder node"
        )
    untasked = [d.path.name for d in demos if not d.task]
    if untasked:
        raise CurationError(
            f"{bags}: {len(untasked)} demos name no task (e.g. {untasked[0]}); bags recorded by "
            "other tools need --task TASK"
        )
    if method in ROLLOUT_METHODS:
        if checkpoint is None and method in INFLUENCE_METHODS:
            raise CurationError(f"method {method} needs --checkpoint (a policy checkpoint dir)")
        ckpt_id = checkpoint_id(Path(checkpoint)) if checkpoint else ""
        rollouts = [e for e in episodes if e.kind == F.KIND_ROLLOUT]
        labeled = [e for e in rollouts if e.success is not None]
        log.info("%d of %d rollouts are labeled", len(labeled), len(rollouts))
        if len(labeled) < min_rollouts:
            raise CurationError(
                f"{bags}: {len(labeled)} of {len(rollouts)} rollouts are labeled, at least "
                f"{min_rollouts} needed; label them with `athena-ros label EPISODE_ID --success` "
                "(or --failure) or on /athena/rollout_labels"
            )
        if method == "demo_score":
            scores = _demo_score(demos, labeled, cfg)
        else:
            scores = _influence_scores(Path(checkpoint), demos, labeled, method, cfg, adapter,
                                       reducer)
    else:
        ckpt_id = checkpoint_id(Path(checkpoint)) if checkpoint else ""
        labeled = []
        scores = _baseline_scores(demos, method, cfg)
    ids = [d.episode_id for d in demos]
    tasks = [d.task for d in demos]
    selection = select(ids, scores, tasks, ratio)
    kept = set(selection.kept)
    outcome = CurationOutcome(
        dataset=bags.name,
        method=method,
        ratio=float(ratio),
        checkpoint_id=ckpt_id,
        demos=[
            DemoResult(i, t, float(s), i in kept)
            for i, t, s in zip(ids, tasks, scores, strict=True)
        ],
        tasks={
            t: {"total": selection.per_task_total[t], "kept": selection.per_task_kept[t]}
            for t in selection.per_task_total
        },
        rollouts_used=len(labeled),
        seconds=time.monotonic() - t0,
        skipped=skipped,
    )
    log.info(
        "%s at ratio %.2f kept %d of %d demos (%s) in %.1f s",
        method, ratio, len(kept), len(ids),
        ", ".join(f"{t} {c['kept']}/{c['total']}" for t, c in outcome.tasks.items()),
        outcome.seconds,
    )
    return outcome


def _influence_scores(
    checkpoint: Path, demos: list[Episode], rollouts: list[Episode], method: str,
    cfg: InfluenceConfig, plugin: str | None = None, reducer: Reducer = LOCAL,
) -> np.ndarray:
    from athena_ros.influence.pipeline import compute_influence

    adapter = _adapter(checkpoint, demos, rollouts, cfg, plugin)
    mii = dataclasses.replace(cfg.mii, method=INFLUENCE_METHODS[method])
    cfg = dataclasses.replace(cfg, mii=mii)
    if method == "cupid":
        cfg = dataclasses.replace(
            cfg, featurize=dataclasses.replace(cfg.featurize, test_quantity="rollout_loss"))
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
    )
    order = {eid: k for k, eid in enumerate(result.demo_ids)}
    return np.array([result.scores.score[order[d.episode_id]] for d in demos])


def _adapter(
    checkpoint: Path, demos: list[Episode], rollouts: list[Episode], cfg: InfluenceConfig,
    plugin: str | None,
):
    """The plug-in's adapter for ``checkpoint``, or ours after checking tasks and inputs."""
    if plugin:
        from athena_ros.influence.plugins import PluginError, load_adapter

        try:
            return load_adapter(plugin, checkpoint, cfg)
        except PluginError as exc:
            raise CurationError(str(exc)) from None
    from athena_ros.policy.adapter import FlowMatchingAdapter
    from athena_ros.policy.checkpoint import CheckpointError, load_policy

    try:
        policy = load_policy(checkpoint)
    except (CheckpointError, OSError) as exc:
        raise CurationError(f"checkpoint {checkpoint}: {exc}") from None
    known = set(policy.config.tasks)
    unknown = sorted({e.task for e in demos + rollouts} - known)
    if unknown:
        raise CurationError(
            f"checkpoint {checkpoint} was trained on tasks {sorted(known)}, the bags have "
            f"{unknown}; train a checkpoint on this dataset (`athena-ros train --bags ...`)"
        )
    spec = policy.config.observation
    for episode in demos + rollouts:
        if spec.object_pose and episode.object_pose is None:
            found = dataclasses.replace(spec, object_pose=False)
            raise CurationError(spec_mismatch(spec, found, f"checkpoint {checkpoint}") +
                                f" ({episode.path} has no object pose)")
    return FlowMatchingAdapter(policy)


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
