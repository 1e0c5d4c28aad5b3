"""One curation job over a dataset of episode bags: the core that the curator node and
``athena-ros curate`` share.

Demos and labeled rollouts are read from ``<bags>``; the method
(:mod:`athena_ros.curation.methods`, one module each: ATHENA's MII, its ablations and
baselines, offline scorers) scores the demos, and the top ``(1 - ratio)`` are kept
(:mod:`athena_ros.curation.select`). The outcome records how the data was read (the format and
the topic mapping, :class:`~athena_ros.episodes.source.SourceReading`) and with which policy
(the adapter and the checkpoint's content hash), so that ``export`` and the finetuner read the
kept demos as the curation did.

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

from athena_ros.curation import methods
from athena_ros.curation.checkpoints import checkpoint_id, checkpoint_spec
from athena_ros.curation.segment import SegmentParams, curate_frames
from athena_ros.curation.select import select
from athena_ros.curation.usable import CurationError
from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.mapping import ATHENA, TopicMapping
from athena_ros.episodes.reader import Episode, load_episodes
from athena_ros.episodes.snapshot import label_state
from athena_ros.influence.config import InfluenceConfig
from athena_ros.influence.coverage import coverage_warnings
from athena_ros.influence.distributed import LOCAL, Reducer
from athena_ros.influence.timesteps import Timesteps

log = logging.getLogger(__name__)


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
    # How the data was read (episodes.source.SourceReading) and by which policy: "spec" (the
    # plug-in asked for, "" for ours), "class" (the adapter's module.class), "checkpoint_id".
    source_reading: dict[str, str] = field(default_factory=dict)
    adapter: dict[str, str] = field(default_factory=dict)
    # The share of the policy's parameters the influence features cover, by module type, and
    # what is left out (influence.coverage.coverage_report); {} for methods without features.
    coverage: dict[str, Any] = field(default_factory=dict)
    # Curation inside a demonstration (curation.stretches): "demo" keeps or removes whole
    # demos; "segment" and "weights" list every scored demo's DemoFrames.to_dict() in
    # ``frames``, and ``timesteps`` names the file beside the result that holds each demo's
    # per-timestep local and cross contributions ("" when none was written).
    granularity: str = "demo"
    frames: list[dict[str, Any]] = field(default_factory=list)
    timesteps: str = ""
    # The episodes read (for the report's plots) and the per-timestep contributions that
    # ``timesteps`` names (written by report_files.write_report); never serialized.
    episodes: list[Episode] = field(default_factory=list, repr=False, compare=False)
    timestep_data: Timesteps | None = field(default=None, repr=False, compare=False)

    @property
    def kept_ids(self) -> list[str]:
        return [d.episode_id for d in self.demos if d.kept]

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(dataclasses.replace(self, episodes=[], timestep_data=None))
        del out["episodes"], out["timestep_data"]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CurationOutcome:
        return cls(**{**data, "demos": [DemoResult(**d) for d in data["demos"]]})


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
    ratio: float | None,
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
    mapping_spec: str | None = None,
    granularity: str = "demo",
    segment: SegmentParams | None = None,
) -> CurationOutcome:
    """Score and select the demos of the dataset ``bags`` with ``method`` (a name of
    :mod:`athena_ros.curation.methods`) at ``ratio`` (None: the method's pre-registered one).

    ``exclude_flagged`` leaves out demos the recorder flagged (lost ``/action`` messages, an
    incomplete recording); they are listed in ``skipped``.

    ``checkpoint`` (a policy checkpoint directory) and at least ``min_rollouts`` labeled
    rollouts are needed by the methods that say so. Bags recorded by other tools are read
    through ``mapping`` (loaded from ``mapping_spec``, recorded in the outcome; default its
    name); ``task`` names the task of bags that carry none. ``adapter`` names a plug-in
    (``package.module:factory`` or an ``athena_ros.adapters`` entry point,
    :mod:`athena_ros.influence.plugins`) that makes the influence adapter for ``checkpoint``;
    without it the checkpoint is our flow-matching policy. ``loaded``: the
    ``load_episodes(bags, ...)`` result when the caller already read it (several methods).
    Features are cached in :func:`feature_cache` of ``report`` (default :func:`report_dir`)
    and ``cache_dir``. ``reducer``: the ranks of a torchrun job (``influence.distributed``);
    every rank returns the outcome.

    ``granularity`` (``curation.stretches.GRANULARITIES``): ``demo`` keeps or removes whole
    demos; ``segment`` removes each demo's harmful stretches and ``weights`` weights its
    frames (:mod:`athena_ros.curation.segment` with ``segment``'s parameters), ``ratio`` then
    the share of frames (of weight) removed; both need a method with per-timestep influence.
    """
    from athena_ros.curation.scoring import ScoringInput
    from athena_ros.episodes.source import reading_of

    t0 = time.monotonic()
    chosen = methods.get(method)
    ratio = methods.resolve_ratio(method, ratio)
    methods.check_granularity(method, granularity)
    if "checkpoint" in chosen.needs and checkpoint is None:
        raise CurationError(f"method {method} needs --checkpoint (a policy checkpoint dir)")
    bags = Path(bags)
    cfg = config or InfluenceConfig.shipped()
    cache = feature_cache(cfg, Path(report) if report else report_dir(bags), cache_dir)
    cfg = dataclasses.replace(cfg, store=dataclasses.replace(cfg.store, root=str(cache)))
    plugin = preload_plugin(adapter, checkpoint, cfg) if "policy" in chosen.needs else None
    spec = None
    if "policy" in chosen.needs and checkpoint is not None and not adapter:
        spec = checkpoint_spec(Path(checkpoint), mapping)  # ours; a plug-in reads its own
    episodes, skipped, demos = _read(bags, loaded, mapping, task, spec, exclude_flagged)
    ckpt_id = checkpoint_id(Path(checkpoint)) if checkpoint else ""
    inp = ScoringInput(bags, episodes, demos, Path(checkpoint) if checkpoint else None, cfg,
                       adapter, skipped, min_rollouts, reducer, plugin=plugin)
    scored = chosen.score(inp)
    demos, labeled = scored.demos, scored.rollouts
    components = inp.details.get("components", {})
    kept, tasks, frames, frame_warnings = _selected(scored, ratio, granularity,
                                                    segment or SegmentParams(), inp.details)
    outcome = CurationOutcome(
        dataset=bags.name,
        method=method,
        ratio=float(ratio),
        checkpoint_id=ckpt_id,
        demos=[DemoResult(d.episode_id, d.task, float(s), d.episode_id in kept,
                          components.get(d.episode_id, {}), d.flagged or "")
               for d, s in zip(demos, scored.scores, strict=True)],
        tasks=tasks,
        rollouts_used=len(labeled),
        seconds=time.monotonic() - t0,
        skipped=skipped,
        warnings=[w for e in episodes for w in e.warnings]
        + coverage_warnings(inp.details.get("coverage", {})) + frame_warnings,
        featurized=scored.featurized,
        labels={e.episode_id: label_state(e.custom_data) for e in labeled},
        source=str(bags.resolve()),
        rollouts=[{"episode_id": r.episode_id, "task": r.task, "label": r.label or ""}
                  for r in labeled],
        config=dataclasses.asdict(cfg),
        timings={**inp.details.get("timings", {}), "total": time.monotonic() - t0},
        coverage=inp.details.get("coverage", {}),
        source_reading=reading_of(bags, mapping, mapping_spec or mapping.name).to_dict(),
        adapter={"spec": adapter or "", "class": inp.details.get("adapter", ""),
                 "checkpoint_id": ckpt_id},
        granularity=granularity,
        frames=frames,
        episodes=demos,
        timestep_data=scored.timesteps,
    )
    _log_kept(outcome)
    return outcome


def _selected(scored: Any, ratio: float, granularity: str, segment: SegmentParams,
              details: dict[str, Any]
              ) -> tuple[set[str], dict[str, dict[str, int]], list[dict[str, Any]], list[str]]:
    """The kept demo ids, the per-task counts, the ``frames`` entries (in the order of
    ``scored.demos``; none for ``demo``) and warnings. A demo counts as kept when it keeps a
    stretch (``segment``) or a frame of positive weight (``weights``)."""
    demos = scored.demos
    if granularity == "demo":
        selection = select([d.episode_id for d in demos], scored.scores,
                           [d.task for d in demos], ratio)
        return set(selection.kept), {
            t: {"total": selection.per_task_total[t], "kept": selection.per_task_kept[t]}
            for t in selection.per_task_total}, [], []
    by_demo, warnings = curate_frames(scored, granularity, ratio, segment, details.get("chunk"))
    kept = {e for e, f in by_demo.items() if f.frame_weights().max(initial=0.0) > 0}
    tasks: dict[str, dict[str, int]] = {}
    for d in sorted(demos, key=lambda d: d.task):
        counts = tasks.setdefault(d.task, {"total": 0, "kept": 0})
        counts["total"] += 1
        counts["kept"] += d.episode_id in kept
    return kept, tasks, [by_demo[d.episode_id].to_dict() for d in demos], warnings


def _read(bags: Path, loaded: tuple[list[Episode], list[Any]] | None, mapping: TopicMapping,
          task: str | None, spec: Any, exclude_flagged: bool
          ) -> tuple[list[Episode], list[str], list[Episode]]:
    """The episodes of ``bags`` (or ``loaded``), the unreadable ones' reasons and the demos
    to score (:func:`_demos`)."""
    try:
        episodes, bad = loaded or load_episodes(bags, mapping=mapping, task=task, spec=spec)
    except EpisodeError as exc:
        raise CurationError(str(exc)) from None
    skipped = [str(b.error) for b in bad]
    for reason in skipped:
        log.warning("skipping %s", reason)
    return episodes, skipped, _demos(bags, episodes, len(bad), skipped, exclude_flagged)


def preload_plugin(adapter: str | None, checkpoint: Path | str | None,
                   cfg: InfluenceConfig) -> Any:
    """The plug-in's adapter, loaded and checked before any episode is read, so a plug-in
    that cannot work is refused at once (CurationError naming it); None without one."""
    if not adapter or checkpoint is None:
        return None
    from athena_ros.influence.plugins import PluginError, load_adapter

    try:
        return load_adapter(adapter, checkpoint, cfg)
    except PluginError as exc:
        raise CurationError(str(exc)) from None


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
