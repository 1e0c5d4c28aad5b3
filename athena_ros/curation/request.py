"""One curation request, spelled out once: :class:`CurationRequest`.

Every door into curation is made from this dataclass, so they cannot drift apart:
``athena-ros curate``'s flags (:func:`add_arguments`, :meth:`CurationRequest.from_namespace`),
the curator node's parameters (:func:`node_parameters`,
:meth:`CurationRequest.from_parameters`; ``config/curator.yaml`` is checked against them by the
tests) and the request torchrun's ranks read (:meth:`~CurationRequest.to_dict`,
:meth:`~CurationRequest.from_dict`). Each field carries ``metadata`` (Kronfluence style):
``help``, and where it applies ``choices``, ``metavar``, ``node_default`` (the node's default
when it differs) and ``node`` (False: the node spells the field otherwise, with the reason).
A field added here reaches all doors without further edits.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from athena_ros import request_fields as fields
from athena_ros.curation import methods
from athena_ros.curation.job import report_dir as default_report_dir
from athena_ros.curation.segment import SegmentParams
from athena_ros.curation.stretches import GRANULARITIES
from athena_ros.curation.usable import CurationError
from athena_ros.request_fields import arg, field_types, plain, typed

LAUNCHERS = ("none", "torchrun")




@dataclass(frozen=True)
class CurationRequest:
    """What to curate and how; the influence options live in ``InfluenceConfig``."""

    bags: Path = field(metadata={
        "help": "dataset directory: one episode per entry (rosbag2 directory, ALOHA .hdf5)",
        "node": "the node curates <bag_root>/<dataset>, the dataset named per request"})
    method: str = arg(methods.DEFAULT_METHOD, methods.registry.help_text(),
                       choices=methods.names())
    ratio: float | None = arg(
        None, "filtering ratio rho: fraction of demos REMOVED (granularity segment: of "
        "frames; weights: of frame weight), in [0, 1) (default: the method's pre-registered "
        "ratio, config/quality_rho.yaml)",
        node_default=-1.0, node_help="; the node's -1: the method's pre-registered ratio")
    checkpoint: Path | None = arg(
        None, "policy checkpoint directory (needed by athena, global, cupid, athena_outlier "
        "and self_influence)",
        node_default="bags/sim_demo_policy")
    mapping: str | None = arg(
        None, "topic mapping for bags recorded by other tools: an installed mapping's name "
        "(interbotix_aloha) or a YAML file (default: our topics)")
    task: str | None = arg(None, "task of bags that do not name one in their custom_data")
    adapter: str | None = arg(
        None, "your own policy: a plug-in `package.module:factory` or the name of an "
        "`athena_ros.adapters` entry point; factory(checkpoint, config) returns the "
        "InfluenceAdapter for the checkpoint (default: our policy)", metavar="MODULE:FACTORY")
    exclude_flagged: bool = arg(
        False, "leave out demos the recorder flagged (lost /action messages, incomplete "
        "recording)")
    min_rollouts: int = arg(2, "refuse influence curation with fewer labeled rollouts")
    launcher: str = arg(
        "none", "torchrun: run the job as nproc ranks (torch.distributed; episodes sharded, "
        "Hessian sketch all-reduced)", choices=LAUNCHERS)
    nproc: int = arg(2, "ranks (processes) with launcher torchrun")
    device: str | None = arg(
        None, "cpu | cuda | cuda:N for the featurizer, RTA products and S (default: the "
        "config's runtime.device)")
    out: Path | None = arg(
        None, "where every output goes: a report directory, or a result JSON FILE.json with "
        "the plots and the feature cache beside it (default: <bags>_report/)")
    cache_dir: Path | None = arg(
        None, "feature cache directory (default: the config's store.root, else features/ in "
        "the report directory); reused while episodes, checkpoint and config are unchanged")
    granularity: str = arg(
        "demo", "what is removed: whole demos, each demo's harmful stretches (segment) or "
        "frame weight (weights: a weight in [0, 1] per frame); segment and weights need "
        f"per-timestep influence: method {' | '.join(methods.per_timestep_names())}",
        choices=GRANULARITIES)
    smooth_frames: int = arg(
        5, "segment, weights: moving-average window of the per-frame influence, in frames")
    min_stretch: int = arg(
        0, "segment: shortest stretch kept or removed, in frames (0: the policy's chunk, "
        "never less)")
    merge_gap: int = arg(
        0, "segment: a kept gap of fewer frames between removed stretches is removed too "
        "(0: none)")
    weight_ramp: float = arg(
        1.0, "weights: width of the ramp from weight 1 to 0, in units of the frame utility "
        "(its terms have RMS 1)")
    export: str | None = arg(
        None, "also export the kept episodes (athena-ros export): rosbag2 (hard-linked bags), "
        "lerobot (a LeRobot v3.0 dataset) or list (their ids)",
        choices=("rosbag2", "lerobot", "list"))
    export_to: Path | None = arg(
        None, "where the export goes, replaced by each curation (default: "
        "<report>/export_<format>)")

    def check(self) -> None:
        """Refuse a request no curation can run, with the reason (:class:`CurationError`)."""
        methods.resolve_ratio(self.method, self.ratio)
        methods.check_granularity(self.method, self.granularity)
        if self.launcher not in LAUNCHERS or self.nproc < 1:
            raise CurationError(f"launcher must be one of {', '.join(LAUNCHERS)} and nproc >= 1,"
                                f" got {self.launcher!r}, {self.nproc}")
        if self.min_stretch < 0:
            raise CurationError(f"min_stretch must be >= 0 (0: the policy's chunk), got "
                                f"{self.min_stretch}")
        try:
            self.segment_params()
        except ValueError as exc:
            raise CurationError(str(exc)) from None

    def segment_params(self) -> SegmentParams:
        """The segmenter's parameters (:mod:`athena_ros.curation.segment`); the minimum
        length is raised to the policy's chunk by the job."""
        return SegmentParams(smooth=self.smooth_frames, min_length=max(1, self.min_stretch),
                             merge_gap=self.merge_gap, weight_ramp=self.weight_ramp)

    def resolved(self) -> CurationRequest:
        """The request with its ratio filled in (the method's pre-registered one when None)."""
        return dataclasses.replace(self, ratio=methods.resolve_ratio(self.method, self.ratio))

    def report_dir(self) -> Path:
        """Where the report goes: ``out`` (the directory of ``out`` when it names a JSON file),
        else :func:`athena_ros.curation.job.report_dir` of ``bags``."""
        if self.out is None:
            return default_report_dir(self.bags)
        return self.out.parent if self.out.suffix == ".json" else self.out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready values (paths as strings)."""
        return {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CurationRequest:
        """The request of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        types = _types()
        if unknown := set(data) - set(types):
            raise ValueError(f"unknown curation request field(s) {sorted(unknown)}")
        return cls(**{k: typed(v, types[k]) for k, v in data.items()})

    @classmethod
    def from_namespace(cls, args: argparse.Namespace) -> CurationRequest:
        """The request of parsed :func:`add_arguments` flags."""
        return cls.from_dict({name: getattr(args, name) for name in _types()})

    @classmethod
    def from_parameters(cls, values: dict[str, Any], bags: Path | str) -> CurationRequest:
        """The request of the node's parameter values (``""`` is None) for dataset ``bags``."""
        values = {k: None if v == "" else v for k, v in values.items()}
        if values.get("ratio") is not None and values["ratio"] < 0:  # ROS has no None
            values["ratio"] = None
        return cls.from_dict({**values, "bags": bags})


def _types() -> dict[str, Any]:
    return field_types(CurationRequest)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One ``--flag`` per request field, with its help, choices and default."""
    fields.add_arguments(parser, CurationRequest)


def node_fields() -> list[dataclasses.Field]:
    """The request fields the curator node declares as parameters of the same name."""
    return fields.node_fields(CurationRequest)


def node_parameters() -> dict[str, tuple[Any, str]]:
    """Parameter name -> (default, help) for the node (ROS parameters have no None: ``""``)."""
    return fields.node_parameters(CurationRequest)
