"""The doors of a request dataclass (Kronfluence's dataclass arguments): one ``--flag`` per
field, one ROS parameter per field the node takes, and the typed values back. A leaf: imports
nothing of the project; :class:`athena_ros.curation.request.CurationRequest` and
:class:`athena_ros.policy.request.TrainRequest` are its requests.

A field's ``metadata``: ``help``, and where it applies ``choices``, ``metavar``,
``node_default`` (the node's default when it differs), ``node_help`` (what the node's help
adds) and ``node`` (False: the node does not take the field, or spells it otherwise).
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from pathlib import Path
from typing import Any


def arg(default: Any, help: str, **extra: Any) -> Any:  # noqa: A002 (Kronfluence's name)
    """A request field with its default, help and further metadata."""
    return dataclasses.field(default=default, metadata={"help": help, **extra})


def field_types(cls: type) -> dict[str, Any]:
    """Field name -> its type, None removed (``Path | None`` -> Path)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        args = [a for a in typing.get_args(hints[f.name]) if a is not type(None)]
        out[f.name] = args[0] if args else hints[f.name]
    return out


def plain(value: Any) -> Any:
    """A JSON- and ROS-ready value (paths as strings)."""
    return str(value) if isinstance(value, Path) else value


def typed(value: Any, kind: Any) -> Any:
    """``value`` as ``kind`` (None stays None; a bool must be one)."""
    if value is None:
        return None
    if kind is bool:
        if not isinstance(value, bool):
            raise ValueError(f"expected true or false, got {value!r}")
        return value
    return kind(value)


def add_arguments(parser: argparse.ArgumentParser, cls: type,
                  skip: tuple[str, ...] = ()) -> None:
    """One ``--flag`` per field of ``cls`` (except ``skip``), with its help, choices and
    default; a field without a default is required, a bool is ``--x/--no-x``."""
    types = field_types(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        meta, kind = f.metadata, types[f.name]
        flag = "--" + f.name.replace("_", "-")
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default,
                                help=meta["help"])
            continue
        extra = {k: meta[k] for k in ("choices", "metavar") if k in meta}
        if f.default is dataclasses.MISSING:
            extra["required"] = True
        else:
            extra["default"] = f.default
        parser.add_argument(flag, type=kind, help=meta["help"], **extra)


def node_fields(cls: type) -> list[dataclasses.Field]:
    """The fields a node declares as parameters of the same name."""
    return [f for f in dataclasses.fields(cls) if f.metadata.get("node", True) is True]


def node_parameters(cls: type) -> dict[str, tuple[Any, str]]:
    """Parameter name -> (default, help) for the node (ROS parameters have no None: ``""``)."""
    out = {}
    for f in node_fields(cls):
        default = f.metadata.get("node_default", f.default)
        out[f.name] = ("" if default is None else plain(default),
                       f.metadata["help"] + f.metadata.get("node_help", ""))
    return out
