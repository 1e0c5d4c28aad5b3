"""Bring your own policy: influence adapters from plug-ins.

A plug-in is a factory ``factory(checkpoint: Path, config: InfluenceConfig) -> adapter`` that
loads the user's checkpoint (with ``torch.load(..., weights_only=True)``) and returns an
:class:`~athena_ros.influence.adapter.InfluenceAdapter`: the model, the noise shape of one
(tau, eps) draw, how an episode becomes samples and samples a batch, and the per-sample
training loss and test quantity of App. A.1 (for a diffusion policy, e.g. the denoising loss
and the squared norm of the predicted noise). It is named on the command line as
``package.module:factory`` or by the name of an entry point in the group
``athena_ros.adapters`` of an installed distribution::

    [project.entry-points."athena_ros.adapters"]
    my_policy = "my_package.influence:make_adapter"

The engine then featurizes the adapter's model as it does ours (Eq. 5; the layers it covers
are logged) and scores demos against the labeled rollouts (Eq. 2, Prop. 4.1).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import torch

from .adapter import InfluenceAdapter

GROUP = "athena_ros.adapters"
_METHODS = ("episode_samples", "collate", "training_loss", "test_quantity")


class PluginError(ValueError):
    """A plug-in that cannot be found, loaded or used; the message names it and the fix."""


def registered() -> dict[str, str]:
    """Entry-point name -> ``module:attr`` of the installed plug-ins."""
    return {ep.name: ep.value for ep in entry_points(group=GROUP)}


def resolve_factory(spec: str) -> Callable[..., Any]:
    """The factory ``spec`` names: ``package.module:factory`` (a dotted attribute path after
    the colon) or an entry point of :data:`GROUP`."""
    if ":" not in spec:
        found = [ep for ep in entry_points(group=GROUP) if ep.name == spec]
        if not found:
            known = ", ".join(sorted(registered())) or "none installed"
            raise PluginError(
                f"adapter {spec!r}: not `package.module:factory` and no entry point of that name "
                f"in group {GROUP} (registered: {known})"
            )
        spec = found[0].value
    module_name, _, attr = spec.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise PluginError(f"adapter {spec!r}: cannot import {module_name} ({exc})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise PluginError(f"adapter {spec!r}: {module_name} has no attribute {attr}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise PluginError(f"adapter {spec!r}: {attr} is not callable")
    return obj


def check_adapter(adapter: Any, spec: str) -> InfluenceAdapter:
    """``adapter`` if it has what the engine uses (see InfluenceAdapter), else PluginError."""
    missing = [m for m in _METHODS if not callable(getattr(adapter, m, None))]
    if not isinstance(getattr(adapter, "model", None), torch.nn.Module):
        missing.append("model (a torch.nn.Module)")
    shape = getattr(adapter, "noise_shape", None)
    if not (isinstance(shape, tuple) and all(isinstance(d, int) and d > 0 for d in shape)):
        missing.append("noise_shape (a tuple of positive ints; () for a policy without draws)")
    act = getattr(adapter, "act", None)
    if act is not None and not callable(act):
        missing.append("act as a method (observation -> action chunk)")
    if missing:
        raise PluginError(
            f"adapter {spec!r} returned {type(adapter).__name__}, which lacks "
            f"{', '.join(missing)} (athena_ros.influence.adapter.InfluenceAdapter)"
        )
    return adapter


def load_adapter(spec: str, checkpoint: Path | str, config: Any) -> InfluenceAdapter:
    """The adapter that plug-in ``spec`` makes for ``checkpoint`` under ``config`` (the
    :class:`~athena_ros.influence.config.InfluenceConfig`). Errors raised by the factory for
    the checkpoint (OSError, ValueError, RuntimeError, KeyError) become PluginError."""
    factory = resolve_factory(spec)
    try:
        adapter = factory(Path(checkpoint), config)
    except PluginError:
        raise
    except (OSError, ValueError, RuntimeError, KeyError) as exc:
        raise PluginError(
            f"adapter {spec!r} could not load checkpoint {checkpoint}: "
            f"{type(exc).__name__}: {exc}"
        ) from None
    return check_adapter(adapter, spec)


def load_actor(spec: str, checkpoint: Path | str, config: Any = None) -> InfluenceAdapter:
    """:func:`load_adapter`, for rollouts: the adapter must offer ``act(observation) -> action
    chunk`` (:mod:`athena_ros.influence.adapter`), else PluginError. ``config`` None: the
    shipped influence config."""
    if config is None:
        from .config import InfluenceConfig

        config = InfluenceConfig.shipped()
    adapter = load_adapter(spec, checkpoint, config)
    if not callable(getattr(adapter, "act", None)):
        raise PluginError(
            f"adapter {spec!r} ({type(adapter).__name__}) has no act(observation) -> action "
            "chunk method: rollouts of a plug-in policy need one (athena_ros.influence.adapter)"
        )
    return adapter
