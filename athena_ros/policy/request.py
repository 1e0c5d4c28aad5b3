"""One training request, spelled out once: :class:`TrainRequest`.

``athena-ros train``'s flags (:func:`add_arguments`, :meth:`TrainRequest.from_namespace`), the
finetuner node's parameters (:func:`node_parameters`, :meth:`TrainRequest.from_parameters`;
``config/finetuner.yaml`` is checked against them by the tests) and ``loop``
(:meth:`athena_ros.nodes.loop.LoopConfig.train_request`) all build this dataclass, and it is
validated once (:meth:`TrainRequest.check`). It turns into the policy and optimizer configs
(:meth:`~TrainRequest.policy_config`, :meth:`~TrainRequest.train_config`) in one place.

Each field carries ``metadata``: ``help``, and where it applies ``metavar``, ``node_default``
(the node's default when it differs) and ``node`` (False: the node does not take it, with the
reason). As in :mod:`athena_ros.curation.request`, a field added here reaches every door.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from typing import Any

from athena_ros import request_fields as fields
from athena_ros.request_fields import arg, field_types

#: ``init`` values with a meaning of their own; anything else is a checkpoint directory or a
#: pretraining recipe (``*.yaml``), see :func:`athena_ros.policy.base.resolve_init`.
SCRATCH, BASE, WARM_START = "scratch", "base", "warm_start"




_CLI_ONLY = "a training knob of `athena-ros train` only; the node trains with its defaults"


@dataclass(frozen=True)
class TrainRequest:
    """How to train one policy: where it starts, its size, budget, seed and observation."""

    init: str = arg(
        SCRATCH, "where training starts: scratch (random weights); base (the base of the "
        "default pretraining recipe, built first when it is not cached); a checkpoint "
        "directory, e.g. a base built by `athena-ros pretrain` (its exact weights, a fresh "
        "optimizer); or a recipe YAML (its base). The finetuner also takes warm_start: continue "
        "base_checkpoint with its optimizer state", metavar="INIT")
    preset: str = arg("small", "policy size from scratch: tiny | small | large (a base "
                       "fixes its own)")
    steps: int = arg(6000, "optimizer steps (from the start point)")
    batch_size: int = arg(256, "samples per optimizer step")
    seed: int = arg(0, "training seed (weights from scratch, batches, noise draws)")
    obs: str | None = arg(
        None, "what the policy observes: proprio (joint positions and velocities), state "
        "(proprio + object pose), images (proprio + the mapping's cameras), joined with + "
        "(images+state); default: the start checkpoint's, else state where the mapping has an "
        "object pose topic, else proprio")
    image_size: str = arg("24x32", "HxW every camera image is resized to (with obs images)")
    mapping: str | None = arg(
        None, "topic mapping of bags recorded by other tools: an installed mapping's name "
        "(interbotix_aloha) or a YAML file; default our topics")
    task: str | None = arg(None, "task of bags that do not name one in their custom_data")
    curation: str | None = arg(
        None, "a curation result JSON (curate --out, or <report>/curation_<method>.json): "
        "train on the demos it keeps and, for a segment or weights result, only on their kept "
        "stretches (each chunked as an episode of its own; one shorter than the chunk H is "
        "dropped), each sample weighted by its frame's weight; read with the mapping the "
        "curation read with", metavar="RESULT.json",
        node="the finetuner trains on the result it is handed (and the report file of it, "
        "its curation_report parameter)")
    threads: int = arg(1, "torch threads", node="the node's threads parameter "
                        "(nodes.common.bound_work: 0 is the free cores' share)")
    lr: float | None = arg(None, "learning rate", node=_CLI_ONLY)
    state_noise: float | None = arg(None, "std (rad) of arm-state noise", node=_CLI_ONLY)
    ema: float | None = arg(None, "decay of the weights' moving average used for rollouts "
                             "(0: off)", node=_CLI_ONLY)
    horizon: int | None = arg(None, "action chunk length H (from scratch)", node=_CLI_ONLY)
    execute: int | None = arg(None, "actions executed per chunk (from scratch)", node=_CLI_ONLY)
    hidden: int | None = arg(None, "override the preset's width", node=_CLI_ONLY)
    blocks: int | None = arg(None, "override the preset's depth", node=_CLI_ONLY)
    keep_checkpoints: int | None = arg(
        None, "K: also keep the last K checkpoints (one each checkpoint_every steps) under "
        "OUT/history, for ensembles (influence.yaml ensemble.checkpoints)", node=_CLI_ONLY)
    checkpoint_every: int | None = arg(None, "steps between checkpoints (default 1000)",
                                        node=_CLI_ONLY)
    trainable: str | None = arg(
        None, "comma-separated fnmatch patterns of the parameters trained, the rest frozen "
        "(blocks.2.*,out.*: a last-layers head on a base); default all", node=_CLI_ONLY)
    members: int = arg(
        1, "K > 1: a cheap ensemble of K fine-tunes from the same start (training seeds seed, "
        "seed + 1, ...; OUT/members/), with OUT/ensemble.yaml for `curate --config` "
        "(policy.ensemble)", node=_CLI_ONLY)

    # ---- validation, once ------------------------------------------------------------
    def check(self) -> None:
        """Raise ``ValueError`` naming the field for a request no training can run."""
        from athena_ros.policy.config import PRESETS

        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; known: {sorted(PRESETS)}")
        if not self.init:
            raise ValueError("init must be scratch, base, warm_start, a checkpoint directory "
                             "or a recipe YAML")
        for name in ("steps", "batch_size", "threads", "horizon", "execute", "hidden",
                     "blocks", "keep_checkpoints", "checkpoint_every", "members"):
            value = getattr(self, name)
            low = 0 if name in ("steps", "threads") else 1
            if value is not None and value < low:
                raise ValueError(f"{name} must be >= {low}, got {value}")
        self.image_hw()

    def image_hw(self) -> tuple[int, int]:
        """``image_size`` as (H, W)."""
        try:
            h, w = (int(v) for v in self.image_size.lower().split("x"))
        except ValueError:
            raise ValueError(f"image_size must be HxW, got {self.image_size!r}") from None
        return h, w

    @property
    def from_scratch(self) -> bool:
        return self.init == SCRATCH

    # ---- what it builds --------------------------------------------------------------
    def spec(self, mapping: Any, start: Any = None) -> Any:
        """The observation spec: ``obs`` over ``mapping`` (an ``episodes.mapping`` Mapping),
        else the start checkpoint's (``start``, a directory), else the mapping's default."""
        from athena_ros.episodes.observation import ObservationSpec, default_spec

        has_pose = bool(mapping.object_pose)
        if self.obs:
            spec = ObservationSpec.parse(self.obs, mapping.cameras, has_pose, self.image_hw())
            if start is not None and not self.from_scratch:
                from athena_ros.policy.checkpoint import read_spec

                if (theirs := read_spec(start)).describe() != spec.describe():
                    raise ValueError(f"obs {self.obs!r} ({spec.describe()}) is not what {start} "
                                     f"observes ({theirs.describe()}); leave obs unset to "
                                     "observe as it does, or train from scratch")
            return spec
        if start is not None:
            from athena_ros.policy.checkpoint import read_spec

            return read_spec(start)
        return default_spec(has_pose)

    def policy_config(self, spec: Any, tasks: tuple[str, ...] = ()) -> Any:
        """The :class:`PolicyConfig` of a policy trained from scratch."""
        from athena_ros.policy.config import PRESETS, PolicyConfig

        overrides = {k: v for k in ("horizon", "execute", "hidden", "blocks")
                     if (v := getattr(self, k)) is not None}
        return PolicyConfig(**{**PRESETS[self.preset], **overrides}, observation=spec,
                            tasks=tuple(tasks))

    def chunk_length(self, spec: Any, init: Any = None) -> int:
        """The chunk length H the policy trains with: the start checkpoint's (``init``, a
        directory), else this request's from scratch (a curation's kept stretches shorter
        than it are not trained on)."""
        if init is not None:
            from athena_ros.policy.checkpoint import read_policy_config

            return read_policy_config(init).horizon
        return self.policy_config(spec).horizon

    def train_config(self, threads: int | None = None, steps: int | None = None) -> Any:
        """The :class:`TrainConfig` (``threads``/``steps`` replace the request's when given)."""
        from athena_ros.policy.config import TrainConfig

        knobs = {k: v for k in ("batch_size", "lr", "state_noise", "ema", "keep_checkpoints",
                                "checkpoint_every") if (v := getattr(self, k)) is not None}
        patterns = tuple(p.strip() for p in (self.trainable or "").split(",") if p.strip())
        return TrainConfig(steps=self.steps if steps is None else steps, seed=self.seed,
                           threads=self.threads if threads is None else threads,
                           trainable=patterns, **knobs)

    # ---- doors -----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainRequest:
        """The checked request of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        types = _types()
        if unknown := set(data) - set(types):
            raise ValueError(f"unknown training request field(s) {sorted(unknown)}")
        request = cls(**{k: None if v is None else types[k](v) for k, v in data.items()})
        request.check()
        return request

    @classmethod
    def from_namespace(cls, args: argparse.Namespace) -> TrainRequest:
        """The request of parsed :func:`add_arguments` flags."""
        return cls.from_dict({name: getattr(args, name) for name in _types()})

    @classmethod
    def from_parameters(cls, values: dict[str, Any]) -> TrainRequest:
        """The request of the node's parameter values (``""`` is None); the fields the node
        does not take keep their defaults."""
        names = {f.name for f in node_fields()}
        return cls.from_dict({k: None if v == "" else v for k, v in values.items()
                              if k in names})

    def node_values(self) -> dict[str, Any]:
        """The node parameters of this request (what ``loop`` passes the finetuner)."""
        return {f.name: "" if (v := getattr(self, f.name)) is None else v for f in node_fields()}


def _types() -> dict[str, Any]:
    return field_types(TrainRequest)


def add_arguments(parser: argparse.ArgumentParser, skip: tuple[str, ...] = ()) -> None:
    """One ``--flag`` per request field (except ``skip``), with its help and default."""
    fields.add_arguments(parser, TrainRequest, skip)


def node_fields() -> list[dataclasses.Field]:
    """The request fields the finetuner declares as parameters of the same name."""
    return fields.node_fields(TrainRequest)


def node_parameters() -> dict[str, tuple[Any, str]]:
    """Parameter name -> (default, help) for the node (ROS parameters have no None: ``""``)."""
    return fields.node_parameters(TrainRequest)
