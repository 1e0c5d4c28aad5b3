"""Which episodes a curation can use: the others become named skips, never an abort."""

from __future__ import annotations

import dataclasses
import logging
from collections import Counter
from pathlib import Path
from typing import Any

from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.reader import Episode

log = logging.getLogger(__name__)


class CurationError(ValueError):
    """A curation request that cannot run; the message names the file and the fix."""


def skip(episode: Episode, exc: Exception, skipped: list[str]) -> None:
    """Record (and log) why ``episode`` is left out: its path and the reason."""
    reason = str(exc) if str(episode.path) in str(exc) else f"{episode.path}: {exc}"
    log.warning("skipping %s", reason)
    skipped.append(reason)


def enough_rollouts(bags: Path, labeled: list[Episode], rollouts: list[Episode],
                    min_rollouts: int, skipped: list[str] | None = None) -> None:
    """Refuse fewer than ``min_rollouts`` labeled rollouts, saying why and how to fix it."""
    if len(labeled) < min_rollouts:
        why = f" usable ({len(skipped)} episodes skipped: {skipped[-1]})" if skipped else ""
        raise CurationError(
            f"{bags}: {len(labeled)} of {len(rollouts)} rollouts are labeled{why}, at least "
            f"{min_rollouts} needed; label them with `athena-ros label EPISODE_ID --success` "
            "(or --failure) or on /athena/rollout_labels"
        )


def observable(episodes: list[Episode], skipped: list[str]) -> list[Episode]:
    """The episodes with a state observation (:meth:`Episode.observations`)."""
    out = []
    for e in episodes:
        try:
            e.observations()
        except EpisodeError as exc:
            skip(e, exc, skipped)
            continue
        out.append(e)
    return out


def usable(policy: Any, checkpoint: Path, episodes: list[Episode], skipped: list[str]
           ) -> list[Episode]:
    """The episodes our policy can score; one that lacks what the policy observes is added to
    ``skipped``. A task of several episodes the checkpoint was not trained on, or an
    observation no episode has, means the wrong checkpoint: the job is refused."""
    from athena_ros.episodes.observation import spec_mismatch

    known = set(policy.config.tasks)
    counts = Counter(e.task for e in episodes)
    # A task of several episodes the checkpoint does not know: the wrong checkpoint. A lone
    # episode of an unknown task looks like a bad bag (a typo): it is skipped below.
    unknown = sorted(t for t in counts if t not in known and counts[t] > 1)
    if unknown:
        raise CurationError(
            f"checkpoint {checkpoint} was trained on tasks {sorted(known)}, the bags have "
            f"{unknown}; train a checkpoint on this dataset (`athena-ros train --bags ...`)"
        )
    spec = policy.config.observation
    if episodes and spec.object_pose and all(e.object_pose is None for e in episodes):
        found = dataclasses.replace(spec, object_pose=False)
        raise CurationError(spec_mismatch(spec, found, f"checkpoint {checkpoint}") +
                            f" ({episodes[0].path} has no object pose)")
    out = []
    for e in episodes:
        try:
            if e.task not in known:
                raise ValueError(f"the only episode of task {e.task!r}, which checkpoint "
                                 f"{checkpoint} was not trained on ({sorted(known)})")
            e.state(spec)  # what the policy observes is there
        except (EpisodeError, ValueError) as exc:
            skip(e, exc, skipped)
            continue
        out.append(e)
    return out
