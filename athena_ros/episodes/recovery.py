"""Recovery at start-up of episodes a crash left behind (a ``.recording`` marker).

Each is repaired in place as after a write error (``recording._finish_repaired``: keep every
complete MCAP chunk) and saved with ``athena.incomplete``; a recovery that fails (still no
space) leaves the marker and is retried later with the same result; an episode with nothing
usable moves to ``<dataset>/.incomplete/``, which no catalog lists.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.mcap_bag import mcap_path
from athena_ros.episodes.mcap_repair import RepairError
from athena_ros.episodes.recording import INCOMPLETE_DIR, MARKER, _finish_repaired

log = logging.getLogger(__name__)


def recover_interrupted(bag_root: Path | str, dataset: str) -> list[tuple[Path, str]]:
    """Repair episodes of ``dataset`` whose recording was interrupted (a marker is left).

    Returns ``(path, outcome)`` pairs: ``"recovered"`` (every complete chunk kept,
    ``athena.incomplete`` set), ``"incomplete"`` (nothing usable: moved to
    ``<dataset>/.incomplete/<episode_id>``) or ``"failed: <why>"`` (left as it is, retried
    by the next call). Never raises for one bad episode.
    """
    root = Path(bag_root) / dataset
    if not root.is_dir():
        return []
    outcomes = []
    for marker_path in sorted(root.glob(f"*/{MARKER}")):
        path = marker_path.parent
        try:
            outcomes.append((path, _recover_one(path)))
        except (OSError, RepairError, ValueError, KeyError) as exc:
            log.warning("could not recover %s yet: %s", path, exc)
            outcomes.append((path, f"failed: {exc}"))
    return outcomes


def _recover_one(path: Path) -> str:
    marker = json.loads((path / MARKER).read_text(encoding="utf8"))
    facts = {
        F.KEY_EPISODE_ID: marker["episode_id"], F.KEY_DATASET: marker["dataset"],
        F.KEY_KIND: marker["kind"], F.KEY_TASK: marker["task"],
    }
    (path / "metadata.yaml.tmp").unlink(missing_ok=True)
    try:
        if not mcap_path(path).exists():
            raise EpisodeError(f"{path}: no MCAP file")
        _finish_repaired(path, facts, "crash")
    except (EpisodeError, RepairError) as exc:
        target = path.parent / INCOMPLETE_DIR / path.name
        target.parent.mkdir(exist_ok=True)
        shutil.rmtree(target, ignore_errors=True)
        path.rename(target)
        log.warning("episode %s could not be recovered (%s); moved to %s", path.name, exc, target)
        return "incomplete"
    log.warning("recovered interrupted episode %s (marked incomplete)", path)
    return "recovered"
