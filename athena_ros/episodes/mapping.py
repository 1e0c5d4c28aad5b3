"""Topic mappings: how a bag's topics and joint names become our 14-D ALOHA arrays.

A mapping lists the state groups and the action groups of a bag; each group is one
``sensor_msgs/JointState`` topic and the joint names to take from it, in ALOHA order
(left waist ... left gripper, right waist ... right gripper). Concatenated, the groups of each
side give the 14 columns. A joint listed under ``normalize`` with ``[closed, open]`` is mapped
linearly to 0 (closed) .. 1 (open), as ALOHA normalizes grippers. Joints are found by name,
so bags that store the joints in another order read the same. The first action group's
message times are the sample clock; every topic is matched to it by nearest stamp inside the
window where all topics have data (:mod:`athena_ros.episodes.align`). ``ranges`` (and the
``[0, 1]`` of a normalized joint) are the calibrated ranges: values far outside are warned about.

Our own layout is :data:`ATHENA`; ``config/mappings/`` has the YAML files (the interbotix
ALOHA layout among them). They are installed with the package in
``<prefix>/share/athena_ros/config/mappings/``; :func:`load_mapping` finds one by name
(``interbotix_aloha``) or path from any directory.
"""

from __future__ import annotations

import site
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from athena_ros.episodes.align import NS, Alignment, Stream, align, check_stamps
from athena_ros.episodes.errors import EpisodeError
from athena_ros.episodes.topics import (
    ACTION,
    JOINT_NAMES,
    LEFT_JOINT_NAMES,
    LEFT_JOINT_STATES,
    OBJECT_POSE,
    RIGHT_JOINT_NAMES,
    RIGHT_JOINT_STATES,
    SIM_CAMERA_TOPICS,
)


@dataclass(frozen=True)
class JointGroup:
    """Consecutive ALOHA columns taken from one JointState topic."""

    topic: str
    joints: tuple[str, ...]
    normalize: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    ranges: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    def calibrated(self) -> dict[int, tuple[float, float]]:
        """Column -> expected (low, high) after normalization: ``ranges``, else [0, 1]."""
        return {k: self.ranges.get(n, (0.0, 1.0)) for k, n in enumerate(self.joints)
                if n in self.ranges or n in self.normalize}

    def rows(self, msgs: Sequence[Any], where: str) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities of :attr:`joints` from each message, normalized.

        A message whose position (or non-empty velocity) list is not as long as its name list
        is refused, naming the topic and the message index.
        """
        pos = np.zeros((len(msgs), len(self.joints)))
        vel = np.zeros((len(msgs), len(self.joints)))
        for i, msg in enumerate(msgs):
            for what, values in (("positions", msg.position), ("velocities", msg.velocity)):
                if len(values) != len(msg.name) and (what == "positions" or len(values)):
                    raise EpisodeError(
                        f"{where}: {self.topic} message {i} has {len(values)} {what} for "
                        f"{len(msg.name)} joint names"
                    )
            index = {n: k for k, n in enumerate(msg.name)}
            try:
                cols = [index[n] for n in self.joints]
            except KeyError as exc:
                raise EpisodeError(
                    f"{where}: {self.topic} message {i} lacks joint {exc.args[0]!r} "
                    f"(it has {list(msg.name)}); check the topic mapping"
                ) from None
            pos[i] = np.asarray(msg.position)[cols]
            if len(msg.velocity):
                vel[i] = np.asarray(msg.velocity)[cols]
        for k, name in enumerate(self.joints):
            if name in self.normalize:
                closed, opened = self.normalize[name]
                pos[:, k] = (pos[:, k] - closed) / (opened - closed)
                vel[:, k] = vel[:, k] / (opened - closed)
        return pos, vel


@dataclass(frozen=True)
class TopicMapping:
    """State and action groups (14 columns each) plus the optional object-pose topic."""

    name: str
    state: tuple[JointGroup, ...]
    action: tuple[JointGroup, ...]
    object_pose: str | None = None
    cameras: tuple[str, ...] = ()
    max_gap_s: float = 10.0

    def __post_init__(self) -> None:
        for side, groups in (("state", self.state), ("action", self.action)):
            width = sum(len(g.joints) for g in groups)
            if width != len(JOINT_NAMES):
                raise ValueError(f"mapping {self.name!r}: {side} has {width} joints, expected 14")

    @property
    def digest(self) -> str:
        """Hash of what the mapping reads (groups, joints, normalization, ranges, pose,
        cameras, gap), not its name or its file's spelling: two files that read a bag alike
        agree."""
        import hashlib
        import json
        from dataclasses import asdict

        content = json.dumps({k: v for k, v in asdict(self).items() if k != "name"},
                             sort_keys=True, default=list)
        return hashlib.sha256(content.encode()).hexdigest()[:16]

    @property
    def topics(self) -> tuple[str, ...]:
        """Topics a bag must contain."""
        return tuple(dict.fromkeys(g.topic for g in self.state + self.action))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TopicMapping:
        def groups(items: Sequence[Mapping[str, Any]]) -> tuple[JointGroup, ...]:
            return tuple(
                JointGroup(
                    topic=str(g["topic"]),
                    joints=tuple(str(j) for j in g["joints"]),
                    normalize={str(k): (float(v[0]), float(v[1]))
                               for k, v in (g.get("normalize") or {}).items()},
                    ranges={str(k): (float(v[0]), float(v[1]))
                            for k, v in (g.get("ranges") or {}).items()},
                )
                for g in items
            )

        try:
            return cls(
                name=str(data.get("name", "unnamed")),
                state=groups(data["state"]),
                action=groups(data["action"]),
                object_pose=data.get("object_pose"),
                cameras=tuple(data.get("cameras") or ()),
                max_gap_s=float(data.get("max_gap_s", 10.0)),
            )
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"invalid topic mapping: {exc!r}") from None

    @classmethod
    def from_yaml(cls, path: Path | str) -> TopicMapping:
        try:
            data = yaml.safe_load(Path(path).read_text(encoding="utf8"))
            return cls.from_dict(data or {})
        except (OSError, yaml.YAMLError, ValueError) as exc:
            raise ValueError(f"{path}: {exc}") from None


#: Calibrated range of a normalized gripper: 0 closed .. 1 open.
_GRIPPERS = {n: (0.0, 1.0) for n in JOINT_NAMES if n.endswith("_gripper")}

#: The layout our recorder and writer produce (topic names in athena_ros.episodes.topics).
ATHENA = TopicMapping(
    name="athena",
    state=(JointGroup(LEFT_JOINT_STATES, LEFT_JOINT_NAMES, ranges=_GRIPPERS),
           JointGroup(RIGHT_JOINT_STATES, RIGHT_JOINT_NAMES, ranges=_GRIPPERS)),
    action=(JointGroup(ACTION, JOINT_NAMES, ranges=_GRIPPERS),),
    object_pose=OBJECT_POSE,
    cameras=SIM_CAMERA_TOPICS,  # read only by a policy that observes images
)

#: A value is warned about when it lies this fraction of its range outside the range.
RANGE_MARGIN = 0.1


@dataclass(frozen=True)
class EpisodeArrays:
    """The arrays of one episode on its sample clock, and what reading them found."""

    clock: np.ndarray  # (T,) int64 ns
    qpos: np.ndarray  # (T, 14)
    qvel: np.ndarray  # (T, 14)
    actions: np.ndarray  # (T, 14)
    object_pose: np.ndarray | None  # (T, 7)
    warnings: tuple[str, ...] = ()


def streams(
    mapping: TopicMapping, stamps: Mapping[str, Sequence[int]], where: str
) -> tuple[Stream, list[Stream]]:
    """The clock stream and the other streams of ``mapping``, their stamps checked."""
    topics = list(mapping.topics)
    if mapping.object_pose and stamps.get(mapping.object_pose):
        topics.append(mapping.object_pose)
    out = {t: Stream(t, np.asarray(stamps[t], dtype=np.int64)) for t in topics}
    for s in out.values():
        check_stamps(s, where, int(mapping.max_gap_s * NS))
    clock = out.pop(mapping.action[0].topic)
    return clock, list(out.values())


def _range_warnings(groups: tuple[JointGroup, ...], arr: np.ndarray, side: str,
                    where: str) -> list[str]:
    out, col = [], 0
    for g in groups:
        for k, (low, high) in g.calibrated().items():
            values = arr[:, col + k]
            margin = RANGE_MARGIN * (high - low)
            bad = np.flatnonzero((values < low - margin) | (values > high + margin))
            if bad.size:
                out.append(
                    f"{where}: {side} {g.joints[k]} ({g.topic}) is outside its calibrated range "
                    f"[{low:g}, {high:g}] at {bad.size} samples (e.g. {values[bad[0]]:.3g} at "
                    f"sample {bad[0]}); check the mapping's calibration"
                )
        col += len(g.joints)
    return out


def episode_arrays(
    mapping: TopicMapping,
    stamps: Mapping[str, Sequence[int]],
    msgs: Mapping[str, Sequence[Any]],
    where: str,
) -> EpisodeArrays:
    """The episode's arrays from deserialized messages by topic (stamps in recording order).

    Refuses bad stamps and gaps (:mod:`~athena_ros.episodes.align`), trims the clock to the
    window where every topic has data (a warning says how much) and warns about values far
    outside the calibrated ranges.
    """
    for topic in mapping.topics:
        if not msgs.get(topic):
            raise EpisodeError(f"{where}: topic {topic} has no messages (mapping {mapping.name})")
    clock, others = streams(mapping, stamps, where)
    al: Alignment = align(clock, others, where, max_offset_ns=int(mapping.max_gap_s * NS) // 2)
    al.index[clock.topic] = np.flatnonzero(al.keep)
    warnings = []
    if al.trimmed:
        warnings.append(
            f"{where}: used {int(al.keep.sum())} of {len(al.keep)} samples, where every topic "
            f"has data: trimmed {al.trimmed_ns[0] / NS:.3f} s at the start and "
            f"{al.trimmed_ns[1] / NS:.3f} s at the end"
        )

    def side(groups: tuple[JointGroup, ...]) -> tuple[np.ndarray, np.ndarray]:
        n = int(al.keep.sum())
        pos, vel, col = np.zeros((n, 14)), np.zeros((n, 14)), 0
        for g in groups:
            p, v = g.rows(msgs[g.topic], where)
            idx = al.index[g.topic]
            pos[:, col : col + len(g.joints)] = p[idx]
            vel[:, col : col + len(g.joints)] = v[idx]
            col += len(g.joints)
        return pos, vel

    qpos, qvel = side(mapping.state)
    actions, _ = side(mapping.action)
    warnings += _range_warnings(mapping.state, qpos, "state", where)
    warnings += _range_warnings(mapping.action, actions, "action", where)
    object_pose = None
    if mapping.object_pose in al.index:
        poses = np.array([
            [p.position.x, p.position.y, p.position.z,
             p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z]
            for p in (m.pose for m in msgs[mapping.object_pose])
        ])
        object_pose = poses[al.index[mapping.object_pose]]
    return EpisodeArrays(clock.stamps[al.keep], qpos, qvel, actions, object_pose,
                         tuple(warnings))


def mapping_dirs() -> list[Path]:
    """Where named mappings are looked for, in order: the ament share directory of athena_ros
    (a colcon or ROS install), ``<prefix>/share/athena_ros/config/mappings`` of this Python
    (``pip install``, also ``--user``), and the source tree's ``config/mappings``."""
    dirs: list[Path] = []
    try:
        from ament_index_python.packages import get_package_share_directory

        dirs.append(Path(get_package_share_directory("athena_ros")) / "config" / "mappings")
    except (ImportError, LookupError, OSError, ValueError):  # no ament index, or not in it
        pass
    for prefix in (sys.prefix, site.getuserbase()):
        dirs.append(Path(prefix) / "share" / "athena_ros" / "config" / "mappings")
    dirs.append(Path(__file__).resolve().parents[2] / "config" / "mappings")
    return list(dict.fromkeys(dirs))


def mapping_names() -> list[str]:
    """Names of the installed mappings (``name`` of ``name.yaml`` in :func:`mapping_dirs`)."""
    return sorted({p.stem for d in mapping_dirs() if d.is_dir() for p in d.glob("*.yaml")})


def mapping_file(spec: str | Path) -> Path:
    """The YAML file of mapping ``spec``: ``spec`` itself when it is a file, else
    ``<name>.yaml`` in the first of :func:`mapping_dirs` that has it (``spec`` a bare name,
    with or without ``.yaml``). Raises ValueError naming the places searched and the names."""
    path = Path(spec).expanduser()
    if path.is_file():
        return path
    name = path.name.removesuffix(".yaml")
    if path.name == str(spec) and name and ".." not in name:
        for directory in mapping_dirs():
            if (directory / f"{name}.yaml").is_file():
                return directory / f"{name}.yaml"
    raise ValueError(
        f"topic mapping {str(spec)!r}: no such file, and no installed mapping of that name "
        f"(known: {', '.join([ATHENA.name, *mapping_names()])}; searched "
        f"{', '.join(str(d) for d in mapping_dirs())})"
    )


def load_mapping(spec: str | Path | None) -> TopicMapping:
    """The topic mapping ``spec`` names (a file or an installed name, :func:`mapping_file`);
    None, ``""`` or ``athena`` is :data:`ATHENA`. Raises ValueError."""
    if spec is None or str(spec) in ("", ATHENA.name):
        return ATHENA
    return TopicMapping.from_yaml(mapping_file(spec))
