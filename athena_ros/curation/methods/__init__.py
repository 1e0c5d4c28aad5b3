"""Curation methods, one module each; :mod:`.registry` lists them and holds the defaults.

To add a method: write ``<name>.py`` here that builds a
:class:`~athena_ros.curation.methods.registry.Method` (its name, one-line summary, family,
needs and scorer) and passes it to :func:`~athena_ros.curation.methods.registry.register`,
plus its test. ``curate``, the curator node, ``bench`` and the docs pick it up from the
registry.
"""

from athena_ros.curation.methods.registry import (
    DEFAULT_METHOD,
    Method,
    check_granularity,
    check_ratio,
    get,
    methods,
    names,
    per_timestep_names,
    register,
    resolve_ratio,
)

__all__ = ["DEFAULT_METHOD", "Method", "check_granularity", "check_ratio", "get", "methods",
           "names", "per_timestep_names", "register", "resolve_ratio"]
