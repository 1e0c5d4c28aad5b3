"""The feature store's disk budget: a size cap, the recorder's free-space reserve, LRU eviction.

A store root (``store.root``) holds one directory per key (:class:`~.store.FeatureStore`).
Before anything is written under the root, the writer takes the root's ``budget.lock`` and
makes room for what it is about to write, *counted before it writes*:

- ``store.max_gb``: the root (every key, temporaries and interrupted evictions included) never
  holds more than this, not even while a file is written: the bytes of the entry come off the
  budget before its first byte is on the disk, and the lock is held until its sidecar is;
- the reserve (``store.min_free_mb``, by default the recorder's ``min_free_mb``): a write never
  leaves less than this free on the store's disk, so a curation cannot stop the robot from
  recording (the recorder refuses to start an episode below it).

Short of room, whole keys are evicted, least recently used first (their ``used`` file's
mtime, touched when a store opens and after each write); a key that a live process has open
(a shared ``flock`` on its ``use.lock``, dropped by the kernel when the process dies) is never
evicted. If that is not enough, :class:`StoreFullError` says what was needed and what is in
the way, and nothing is written.

An eviction first renames the key's directory to ``.evicting-<digest>`` (atomic: no reader
or opener ever sees half a key), then deletes the files. A process killed meanwhile leaves
that directory, which no key resolves to; the next budget pass under the lock (a write, or
``athena-ros cache prune``) deletes it first, so a rerun ends where an uninterrupted one would.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import shutil
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from athena_ros.atomic import fault_point, locked

from .config import StoreConfig

#: The recorder's built-in ``min_free_mb`` (its ROS parameter's default): ``start_episode``
#: refuses with less free space under its bag root. ``nodes/recorder.py`` declares its
#: parameter with this value; the store keeps the same reserve free.
MIN_FREE_MB = 1024.0
#: The recorder's parameters file, as ``ros2 run athena_ros recorder --params-file`` reads it.
RECORDER_PARAMS = Path("config") / "recorder.yaml"
BLOCK = 4096  # bytes a small file or a directory takes at least
EVICTING = ".evicting-"
LOCK = "budget.lock"


class StoreFullError(OSError):
    """The store's disk is full, over quota, or the write does not fit the store's budget:
    what failed, with the way out."""

    def __str__(self) -> str:
        return str(self.strerror)


def _params_files() -> list[Path]:
    """Where the recorder's parameters are: the working directory's ``config/``, the source
    tree's, then the installed package's share directory (the venv's, each ament prefix's)."""
    prefixes = [sys.prefix, *filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(":"))]
    return [RECORDER_PARAMS, Path(__file__).resolve().parents[2] / RECORDER_PARAMS] + [
        Path(p) / "share" / "athena_ros" / RECORDER_PARAMS for p in prefixes]


def recorder_min_free_mb(params: Path | str | None = None) -> float:
    """The recorder's ``min_free_mb``: from ``params`` (a ROS parameters YAML), else from the
    first recorder parameters file found (:func:`_params_files`), else :data:`MIN_FREE_MB`."""
    for path in [Path(params)] if params else _params_files():
        try:
            data = yaml.safe_load(path.read_text(encoding="utf8")) or {}
        except FileNotFoundError:
            continue
        value = ((data.get("recorder") or {}).get("ros__parameters") or {}).get("min_free_mb")
        if value is not None:
            return float(value)
    return MIN_FREE_MB


@dataclass(frozen=True)
class StoreBudget:
    """What a store root may take: at most ``max_bytes`` (None: no cap), and never leave less
    than ``reserve_bytes`` free on its disk."""

    max_bytes: int | None = None
    reserve_bytes: int = 0

    @classmethod
    def from_config(cls, cfg: StoreConfig) -> StoreBudget:
        """``store.max_gb`` and ``store.min_free_mb`` (null: the recorder's reserve)."""
        cap = None if cfg.max_gb is None else int(cfg.max_gb * 1e9)
        mb = recorder_min_free_mb() if cfg.min_free_mb is None else float(cfg.min_free_mb)
        if (cap is not None and cap < 0) or mb < 0:
            raise ValueError(f"store.max_gb and store.min_free_mb must be >= 0, got "
                             f"{cfg.max_gb} and {cfg.min_free_mb}")
        return cls(cap, int(mb * 1e6))

    def describe(self) -> str:
        cap = "no cap" if self.max_bytes is None else f"store.max_gb {self.max_bytes / 1e9:g}"
        return f"{cap}, {self.reserve_bytes / 1e6:g} MB kept free"


def allocated(nbytes: int) -> int:
    """What a file of ``nbytes`` takes on the disk, at most (whole blocks)."""
    return -(-max(nbytes, 1) // BLOCK) * BLOCK


def disk_bytes(path: Path) -> int:
    """Bytes under ``path`` (itself included), each file as the larger of its size and its
    allocated blocks; files that vanish meanwhile count nothing."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        return 0
    total = max(st.st_size, st.st_blocks * 512)
    if path.is_dir() and not path.is_symlink():
        with contextlib.suppress(FileNotFoundError):
            for child in os.scandir(path):
                total += disk_bytes(Path(child.path))
    return total


@dataclass
class KeyInfo:
    """One key directory of a store root, as ``athena-ros cache du`` lists it."""

    path: Path
    bytes: int
    entries: int
    last_used: float  # epoch seconds
    in_use: bool
    key: dict[str, Any] | None  # the manifest, None when unreadable

    @property
    def digest(self) -> str:
        return self.path.name


def is_key_dir(path: Path) -> bool:
    return path.is_dir() and not path.name.startswith(".") and (path / "manifest.json").exists()


def _last_used(path: Path) -> float:
    for name in ("used", "manifest.json"):  # a key written before the budget has no 'used'
        with contextlib.suppress(FileNotFoundError):
            return (path / name).stat().st_mtime
    return 0.0


def touch_used(path: Path) -> None:
    """Mark the key at ``path`` used now (its ``used`` file's mtime; an empty file)."""
    used = path / "used"
    with contextlib.suppress(FileNotFoundError):  # the key was evicted meanwhile
        used.touch()
        os.utime(used)


def in_use(path: Path) -> bool:
    """True when a live process holds the key at ``path`` open."""
    with _try_exclusive(path) as free:
        return not free


@contextlib.contextmanager
def _try_exclusive(path: Path) -> Iterator[bool]:
    """Hold the key's ``use.lock`` exclusively, if no store has it open; yield whether so."""
    try:
        fd = os.open(path / "use.lock", os.O_RDWR | os.O_CREAT, 0o644)
    except FileNotFoundError:  # the key is gone
        yield False
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)


def hold_key(path: Path, create: bool = True) -> int | None:
    """Open the key at ``path`` for use: a shared lock on its ``use.lock`` that keeps it from
    eviction until the descriptor is closed; its directory is made when missing (``create``),
    else None is returned. Retried when an eviction renamed the directory meanwhile."""
    while True:
        if create:
            path.mkdir(parents=True, exist_ok=True)
        elif not (path / "manifest.json").exists():
            return None
        try:
            fd = os.open(path / "use.lock", os.O_RDWR | os.O_CREAT, 0o644)
        except FileNotFoundError:  # evicted meanwhile
            continue
        fcntl.flock(fd, fcntl.LOCK_SH)
        try:
            if os.fstat(fd).st_ino == (path / "use.lock").stat().st_ino:
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)  # evicted meanwhile: the lock is on the renamed directory's file


def keys(root: Path) -> list[KeyInfo]:
    """Every key of the store root ``root``, least recently used first."""
    out = []
    with contextlib.suppress(FileNotFoundError):
        for child in sorted(root.iterdir()):
            if not is_key_dir(child):
                continue
            try:
                manifest = json.loads((child / "manifest.json").read_text())
            except (OSError, ValueError):
                manifest = None
            entries = sum(1 for p in child.glob("*.json") if p.name != "manifest.json")
            out.append(KeyInfo(child, disk_bytes(child), entries, _last_used(child),
                               in_use(child), manifest))
    return sorted(out, key=lambda k: (k.last_used, k.digest))


def usage(root: Path) -> int:
    """Bytes the store root takes, its own directory excepted (what ``store.max_gb`` caps)."""
    with contextlib.suppress(FileNotFoundError):
        return sum(disk_bytes(Path(c.path)) for c in os.scandir(root))
    return 0


def _remove_tree(path: Path) -> None:
    """Delete ``path`` file by file (``store.evict.unlink`` kill points), then its folders."""
    for dirpath, dirnames, filenames in os.walk(path, topdown=False):
        for name in filenames:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(os.path.join(dirpath, name))
            fault_point("store.evict.unlink")
        for name in dirnames:
            with contextlib.suppress(FileNotFoundError):
                os.rmdir(os.path.join(dirpath, name))
    with contextlib.suppress(FileNotFoundError):
        os.rmdir(path)


def finish_evictions(root: Path) -> list[Path]:
    """Delete what killed evictions left (``.evicting-*``); call under the root's lock."""
    done = []
    with contextlib.suppress(FileNotFoundError):
        for child in sorted(root.iterdir()):
            if child.name.startswith(EVICTING) and child.is_dir():
                _remove_tree(child)
                done.append(child)
    return done


def evict(key: Path) -> bool:
    """Remove the key at ``key`` whole, unless a live process has it open (False); call
    under the root's lock. Renamed first, so a kill leaves no half key."""
    with _try_exclusive(key) as free:
        if not free:
            return False
        tomb = key.with_name(EVICTING + key.name)
        if tomb.exists():  # an older eviction of the same key, interrupted
            _remove_tree(tomb)
        os.replace(key, tomb)
        fault_point("store.evict.renamed")
    _remove_tree(tomb)
    return True


@contextlib.contextmanager
def budget_lock(root: Path) -> Iterator[None]:
    """The root's lock: one writer or pruner of the root at a time."""
    root.mkdir(parents=True, exist_ok=True)
    with locked(root / LOCK):
        yield


def _short(root: Path, need: int, budget: StoreBudget) -> tuple[str, str] | None:
    """(which limit, why) ``need`` more bytes do not fit now; None when they do."""
    if budget.max_bytes is not None:
        used = usage(root)
        if used + need > budget.max_bytes:
            return "cap", (f"the store holds {used / 1e6:.1f} MB and store.max_gb is "
                           f"{budget.max_bytes / 1e9:g}")
    free = shutil.disk_usage(root).free
    if free - need < budget.reserve_bytes:
        return "disk", (f"its disk has {free / 1e6:.1f} MB free and "
                        f"{budget.reserve_bytes / 1e6:g} MB are kept free for recording (the "
                        "recorder's min_free_mb; store.min_free_mb)")
    return None


def make_room(root: Path, need: int, budget: StoreBudget, what: str) -> list[Path]:
    """Evict least recently used keys until ``need`` bytes fit ``budget``; return the keys
    evicted. Call under :func:`budget_lock`. :class:`StoreFullError` when they cannot fit."""
    finish_evictions(root)
    evicted: list[Path] = []
    short = _short(root, need, budget)
    if short is None:
        return evicted
    if budget.max_bytes is not None and need > budget.max_bytes:
        raise StoreFullError(errno.ENOSPC, (
            f"feature store {root}: {what} takes {need / 1e6:.1f} MB, more than store.max_gb "
            f"({budget.max_bytes / 1e9:g}) allows: raise store.max_gb"))
    for info in keys(root):
        if not info.in_use and evict(info.path):
            evicted.append(info.path)
            if (short := _short(root, need, budget)) is None:
                return evicted
    limit, why = short
    held = ", ".join(k.digest for k in keys(root)) or "none"
    way_out = ("raise store.max_gb" if limit == "cap" else "free space and run again")
    head = ("no room within store.max_gb" if limit == "cap"
            else "no space left on the device (less its reserve)")
    raise StoreFullError(errno.ENOSPC, (
        f"feature store {root}: {head} for {what} ({need / 1e6:.1f} MB): {why}; evicted "
        f"{len(evicted)} unused key(s), the rest are in use ({held}); complete entries are "
        f"kept: {way_out}, or remove keys with `athena-ros cache prune`"))


@dataclass
class Pruned:
    """What :func:`prune` removed (or would), and the keys it left because they are in use."""

    removed: list[KeyInfo]
    in_use: list[KeyInfo]
    leftovers: list[Path]  # interrupted evictions finished


def prune(root: Path, *, everything: bool = False, older_than_s: float | None = None,
          to_bytes: int | None = None, dry_run: bool = False,
          now: float | None = None) -> Pruned:
    """Remove whole keys of ``root``, least recently used first: all of them, those unused for
    ``older_than_s`` seconds, and/or as many as it takes to bring the root to ``to_bytes``.
    Keys a live process holds open are never removed (listed in ``in_use``)."""
    if not (everything or older_than_s is not None or to_bytes is not None):
        raise ValueError("prune what: everything, older_than_s or to_bytes")
    now = time.time() if now is None else now
    with budget_lock(root):
        leftovers = [] if dry_run else finish_evictions(root)
        found = keys(root)
        total = usage(root)
        removed, busy = [], []
        for info in found:
            wanted = everything or (older_than_s is not None
                                    and now - info.last_used >= older_than_s)
            if to_bytes is not None and total > to_bytes:
                wanted = True
            if not wanted:
                continue
            if info.in_use or (not dry_run and not evict(info.path)):
                busy.append(info)
                continue
            removed.append(info)
            total -= info.bytes
    return Pruned(removed, busy, leftovers)
