"""The recording session's marker and its repair after a write error or a crash.

:func:`write_marker` leaves ``.recording`` (the episode facts) in an episode directory while
it is recorded; :func:`finish_repaired` repairs its MCAP in place (every complete chunk kept)
and writes ``metadata.yaml`` marked incomplete, for
:class:`~athena_ros.episodes.recording.RecordingSession` after a write error and for
:func:`~athena_ros.episodes.recovery.recover_interrupted` after a crash.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import yaml

from athena_ros.episodes import facts as F
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.mcap_bag import TopicInfo, bag_metadata, mcap_path, write_metadata_yaml
from athena_ros.episodes.mcap_repair import repair
from athena_ros.episodes.topics import ACTION
from athena_ros.episodes.writer import TYPESTORE

log = logging.getLogger(__name__)

MARKER = ".recording"
KEY_INCOMPLETE = F.KEY_INCOMPLETE
KEY_RECOVERED_FROM = "athena.recovered_from"


def write_marker(path: Path, dataset: str, episode_id: str, kind: str, task: str) -> None:
    marker = {"dataset": dataset, "episode_id": episode_id, "kind": kind, "task": task}
    tmp = path / (MARKER + ".tmp")
    tmp.write_text(json.dumps(marker), encoding="utf8")
    os.replace(tmp, path / MARKER)


def finish_repaired(path: Path, facts: dict[str, str], why: str) -> Path:
    """Repair the episode's MCAP in place and write metadata.yaml marked incomplete.

    Raises :class:`EpisodeError` (nothing changed beyond the repair) if no ``/action`` message
    survived; OSError/RepairError if the disk refuses (safe to retry).
    """
    done = repair(mcap_path(path))
    schemas = {s.id: s.name for s in done.schemas.values()}
    topics = []
    for cid, channel in sorted(done.channels.items()):
        msgtype = schemas.get(channel.schema_id, "")
        qos = channel.metadata.get("offered_qos_profiles", "")
        rihs01 = TYPESTORE.hash_rihs01(msgtype) if msgtype in TYPESTORE.types else ""
        topics.append(TopicInfo(channel.topic, msgtype, yaml.safe_load(qos) or [], rihs01,
                                done.counts.get(cid, 0)))
    length = sum(t.count for t in topics if t.name == ACTION)
    if length == 0:
        raise EpisodeError(f"{path}: no {ACTION} message reached the disk")
    facts = {**facts, F.KEY_LENGTH: str(length), KEY_INCOMPLETE: "true", KEY_RECOVERED_FROM: why}
    write_metadata_yaml(path, bag_metadata(mcap_path(path).name, topics, done.start_ns,
                                           done.end_ns, facts))
    (path / MARKER).unlink(missing_ok=True)
    log.warning("episode %s saved incomplete (%s): %d samples, %d bytes cut off", path, why,
                length, done.dropped_bytes)
    return path
