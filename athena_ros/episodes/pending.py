"""Labels waiting for their episode's bag to be complete, journaled so a restart keeps them.

A label for an episode that still has a ``.recording`` marker (recording, or interrupted and
not yet recovered) cannot be written yet: metadata.yaml is only final when the recorder closes
the bag, or repairs it after a crash (the recorder's start-up recovery). Such labels wait in
``<dataset>/.pending_labels.json`` (replaced atomically on every change, removed when empty;
a dot-name, so no catalog lists it), and :func:`episode_state` tells when each can be written.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.recording import INCOMPLETE_DIR, MARKER

JOURNAL_NAME = ".pending_labels.json"


@dataclass(frozen=True)
class PendingLabel:
    episode_id: str
    success: bool
    source: str
    note: str
    stamp_ns: int


class PendingLabels:
    """The pending labels of one dataset directory, in arrival order."""

    def __init__(self, dataset_dir: Path) -> None:
        self.path = Path(dataset_dir) / JOURNAL_NAME
        self.labels: list[PendingLabel] = []

    def load(self) -> list[str]:
        """Read the journal (if any); returns a warning per entry that was not understood."""
        if not self.path.exists():
            return []
        try:
            rows = json.loads(self.path.read_text(encoding="utf8"))
            if not isinstance(rows, list):
                raise ValueError("not a JSON list")
        except (OSError, ValueError) as exc:
            return [f"{self.path}: unreadable, no pending label replayed ({exc})"]
        problems = []
        for row in rows:
            try:
                label = PendingLabel(**row)
                if not (isinstance(label.episode_id, str) and isinstance(label.success, bool)
                        and isinstance(label.stamp_ns, int)):
                    raise TypeError("wrong field types")
            except TypeError as exc:
                problems.append(f"{self.path}: entry {row!r} dropped ({exc})")
                continue
            self.labels.append(label)
        return problems

    def add(self, label: PendingLabel) -> None:
        self.labels.append(label)
        self._save()

    def of(self, episode_id: str) -> list[PendingLabel]:
        return [p for p in self.labels if p.episode_id == episode_id]

    def remove(self, episode_id: str) -> None:
        """Forget the labels of ``episode_id`` (after they were written or rejected: a crash
        in between writes a label twice, into its history, rather than losing it)."""
        if self.of(episode_id):
            self.labels = [p for p in self.labels if p.episode_id != episode_id]
            self._save()

    def episode_ids(self) -> list[str]:
        return list(dict.fromkeys(p.episode_id for p in self.labels))

    def _save(self) -> None:
        if not self.labels:
            self.path.unlink(missing_ok=True)
            return
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", encoding="utf8") as out:
            json.dump([asdict(p) for p in self.labels], out, indent=1)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, self.path)


def episode_state(path: Path) -> tuple[str, str]:
    """``(state, reason)`` of the episode directory ``path`` for a pending label: ``wait``
    (recording, or interrupted and not yet recovered), ``ready`` (bag complete: write the
    label) or ``gone`` (discarded, removed or unrecoverable: reject it with the reason)."""
    if (path / MARKER).exists():  # removed only once metadata.yaml is final
        return "wait", "recording"
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return "ready", ""
        return "gone", f"{path} has neither a .recording marker nor metadata.yaml"
    if (path.parent / INCOMPLETE_DIR / path.name).exists():
        return "gone", (f"its recording could not be recovered (moved to "
                        f"{path.parent / INCOMPLETE_DIR / path.name})")
    return "gone", "the episode was discarded or removed before its bag was complete"


def recording_kind(path: Path) -> str:
    """The episode kind written in the ``.recording`` marker of ``path``."""
    try:
        kind = json.loads((path / MARKER).read_text(encoding="utf8"))["kind"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise EpisodeError(f"{path / MARKER}: unreadable recording marker ({exc})") from None
    return str(kind)
