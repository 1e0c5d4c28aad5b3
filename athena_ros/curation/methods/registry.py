"""The registry of curation methods: one :class:`Method` per module of
``athena_ros/curation/methods/`` (LeRobot and Kronfluence register their policies and
strategies the same way), and the one place the default request comes from.

Each module builds a :class:`Method` and passes it to :func:`register`; :func:`methods`
imports every module of the package once, so adding a method is adding one module (and its
test). Everything that lists or checks methods derives from here: ``curate``'s ``--method``
choices and help, the curator node's validation, ``bench quality``'s method lists and the
default method and ratio of every door (CLI, node, ``loop``, ``make demo``, ``bench``).

A method's ratio, when a request gives none, is its pre-registered rho from
``config/quality_rho.yaml`` (written by ``bench quality --preregister`` on the development
seeds, RESULTS.md), else its ``fallback_rho``. The ratio is validated once, here
(:func:`check_ratio`): the fraction of demos removed, in [0, 1).
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from athena_ros.curation.usable import CurationError

if TYPE_CHECKING:
    from athena_ros.curation.scoring import Scored, ScoringInput

#: What a method may need: a policy checkpoint, labeled rollouts, and the policy itself
#: (ours or a plug-in's adapter for the checkpoint, which also decides how episodes are read).
NEEDS = ("checkpoint", "rollouts", "policy")
INFLUENCE_NEEDS = frozenset(NEEDS)
#: Kinds of method, for the benchmark's tables: influence, screened (influence screened by an
#: offline score), rollout (rollouts without influence), offline (no rollouts), baseline (App. B.3).
FAMILIES = ("influence", "screened", "rollout", "offline", "baseline")
#: The method every door uses by default: the pre-registered evaluation's best curation,
#: ATHENA screened by the action-outlier score (RESULTS.md: 23.3% vs 9.0% with full data,
#: paired +14.3 [+7.6, +21.1] over six evaluation seeds).
DEFAULT_METHOD = "athena_outlier"
RHO_FILE = "quality_rho.yaml"

_REGISTRY: dict[str, Method] = {}


@dataclass(frozen=True)
class Method:
    """A curation method: its name, what it needs, and its scorer (higher is kept first)."""

    name: str
    summary: str  # one line for ``--help`` and the docs
    score: Callable[[ScoringInput], Scored] = field(repr=False)
    family: str = "offline"
    needs: frozenset[str] = frozenset()
    order: int = 100  # place in listings (help, benchmark tables)
    fallback_rho: float = 0.25  # the ratio without a pre-registered one
    # Its scorer gives every demo's per-timestep influence (Scored.timesteps), so it can curate
    # inside demos: granularity segment or weights (curation.segment).
    per_timestep: bool = False

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ValueError(f"method name {self.name!r} is not an identifier")
        if self.family not in FAMILIES or not self.needs <= set(NEEDS):
            raise ValueError(f"method {self.name}: family {self.family!r} must be one of "
                             f"{FAMILIES} and needs {sorted(self.needs)} a subset of {NEEDS}")
        check_ratio(self.fallback_rho)

    @property
    def rho(self) -> float:
        """The ratio a request for this method gets when it gives none."""
        return ratio_of(self.name)


def register(method: Method) -> Method:
    """Add ``method``; a second method of the same name is refused."""
    if method.name in _REGISTRY and _REGISTRY[method.name] is not method:
        raise ValueError(f"curation method {method.name!r} is registered twice")
    _REGISTRY[method.name] = method
    return method


@lru_cache(maxsize=1)
def _discover() -> None:
    """Import every module of this package once (each registers its method)."""
    package = importlib.import_module(__name__.rpartition(".")[0])
    for info in pkgutil.iter_modules(package.__path__):
        if info.name != "registry":
            importlib.import_module(f"{package.__name__}.{info.name}")


def methods(family: str | None = None) -> dict[str, Method]:
    """The registered methods (of ``family``) in listing order."""
    _discover()
    found = sorted(_REGISTRY.values(), key=lambda m: (m.order, m.name))
    return {m.name: m for m in found if family is None or m.family == family}


def names(family: str | None = None) -> tuple[str, ...]:
    """The methods' names (of ``family``) in listing order."""
    return tuple(methods(family))


def get(name: str) -> Method:
    """The method ``name``; :class:`CurationError` naming the known ones otherwise."""
    found = methods().get(name)
    if found is None:
        raise CurationError(f"unknown method {name!r}; choose one of {', '.join(names())}")
    return found


def check_granularity(method: str, granularity: str) -> None:
    """Curation inside demos (``segment``, ``weights``) needs a method with per-timestep
    influence; :class:`CurationError` naming them otherwise (and for an unknown granularity)."""
    from athena_ros.curation.stretches import GRANULARITIES

    if granularity not in GRANULARITIES:
        raise CurationError(f"unknown granularity {granularity!r}; choose one of "
                            f"{', '.join(GRANULARITIES)}")
    if granularity != "demo" and not get(method).per_timestep:
        raise CurationError(
            f"granularity {granularity} needs per-timestep influence, which method {method} "
            f"does not give; use one of {', '.join(per_timestep_names())}")


def per_timestep_names() -> tuple[str, ...]:
    """The methods that can curate inside demos (granularity segment or weights)."""
    return tuple(m.name for m in methods().values() if m.per_timestep)


def check_ratio(ratio: float) -> None:
    """The one bound of a filtering ratio: the fraction of demos removed, in [0, 1)."""
    if not 0.0 <= ratio < 1.0:
        raise CurationError(f"ratio (fraction of demos removed) must be in [0, 1), got {ratio}")


def resolve_ratio(method: str, ratio: float | None) -> float:
    """``ratio`` checked, or the method's pre-registered one when None; an unknown
    ``method`` is refused either way."""
    known = get(method)
    value = known.rho if ratio is None else float(ratio)
    check_ratio(value)
    return value


def ratio_of(method: str, path: Path | str | None = None) -> float:
    """The method's pre-registered ratio in ``path`` (default the shipped
    ``config/quality_rho.yaml``), else its ``fallback_rho``."""
    return preregistered(path).get(method, get(method).fallback_rho)


def help_text() -> str:
    """``--method``'s help: every method with its one-line summary."""
    return "; ".join(f"{m.name}: {m.summary}" for m in methods().values()) + \
        f" (default {DEFAULT_METHOD})"


def load_rhos(path: Path | str) -> dict[str, float]:
    """``method -> rho`` of a pre-registration file; :class:`CurationError` when malformed."""
    try:
        doc = yaml.safe_load(Path(path).read_text(encoding="utf8"))
    except (OSError, yaml.YAMLError) as exc:
        raise CurationError(f"cannot read the pre-registration {path}: {exc}") from None
    rho = doc.get("rho") if isinstance(doc, dict) else None
    if not isinstance(rho, dict) or not rho or not all(
            isinstance(m, str) and isinstance(r, (int, float)) and 0 < r < 1
            for m, r in rho.items()):
        raise CurationError(f"pre-registration {path} needs `rho: {{method: ratio in (0, 1)}}`")
    return {m: float(r) for m, r in rho.items()}


def preregistered(path: Path | str | None = None) -> dict[str, float]:
    """The pre-registered ratios: ``path``, else the shipped ``config/quality_rho.yaml``."""
    if path is None:
        from athena_ros.config_files import config_path

        path = config_path(RHO_FILE)
    return _rhos(str(Path(path).resolve()))


@lru_cache(maxsize=8)
def _rhos(path: str) -> dict[str, float]:
    return load_rhos(path)

