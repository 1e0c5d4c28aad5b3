"""On-disk feature store: per-episode, per-sample projected gradients (rows of G).

Layout: ``<root>/<key digest>/manifest.json`` plus, per finished episode, ``<h>.npy``
(H_i x P rows), ``<h>.json`` (episode id, content version, sample ids, shape, dtype and the
SHA-256 of the rows' bytes) and ``<h>.lock``, ``h`` a hash of the episode id and its content
version (:func:`episode_versions`: :attr:`athena_ros.episodes.Episode.content_digest`, which
covers every array and fact a curation reads): a changed episode gets other files and is
featurized again. The key is (checkpoint hash, objective, projection config, noise config,
dtype, P): a changed checkpoint or config lands in a different directory, so stale features
are never reused. Only features are stored; the Hessian stage and the scores are recomputed
by every run from them.

Crash consistency. Each file is written to a temporary unique to its writer (pid + random)
and ``os.replace`` d after an fsync (:func:`athena_ros.atomic.write_atomic`), the
``.json`` last: a run killed at any moment leaves complete entries, the old file or
temporaries (removed by the next run once their writer is dead). On read an entry counts only
if its ``.json`` parses, names the episode and version, and the ``.npy`` has the recorded
shape, dtype and checksum; anything else (torn, truncated, overwritten) is logged and treated
as missing, so the episode is featurized again. A full disk raises :class:`StoreFullError`,
naming the store, with every complete entry kept.

Budget (:mod:`.store_budget`: ``store.max_gb``, the recorder's ``min_free_mb``). Every write
makes room first, evicting unused keys. A store holds its key open (``use.lock``, so it is not
evicted) from its opening, or for a new key from its first write (its directory and manifest
are made then, off the budget), to :meth:`close`, its collection or its process's death.

Forms (``store.form``, part of the key). ``plain``: the rows as ``featurize.dtype``;
``float16``: each entry scaled by a power of two (``scale_exp`` in the sidecar: nothing
overflows), half of float32's bytes, read back as ``featurize.dtype``.

Sharing. Several processes (two curations, the curator node and a CLI run, torchrun ranks)
may use one store at once. Shared without a lock: reading entries (a reader sees complete
files only, and checks them). Locked: creating ``manifest.json`` (``manifest.lock``) and
writing one episode's entry (``<h>.lock``, held from the check that it is missing through
featurization to the ``.json``), so two runs never write one entry at once and the second
reuses the first's features instead of computing them again. The locks are ``fcntl.flock``:
the kernel drops a dead process's lock, so none is ever stale. Reading streams row blocks
from memory-mapped files, so memory stays bounded by the block size; the checksum costs one
extra read of each entry per process.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import json
import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from athena_ros.atomic import clean_temporaries, locked, write_atomic

from .config import FeaturizeConfig, ProjectionConfig, StoreConfig
from .store_budget import (
    BLOCK,
    StoreBudget,
    StoreFullError,
    allocated,
    budget_lock,
    hold_key,
    make_room,
    touch_used,
)

logger = logging.getLogger(__name__)
_FULL = (errno.ENOSPC, errno.EDQUOT)
FORMS = ("plain", "float16")


class _Writes:
    """A file seen through its ``write`` alone, so ``np.save`` writes with it: on a real file
    numpy writes directly, and a short write on a full disk then comes back as an OSError
    with no errno ("N requested and M written"), which would not be recognized as full."""

    def __init__(self, fh: Any) -> None:
        self.write = fh.write


def checkpoint_hash(model: torch.nn.Module) -> str:
    """SHA-256 over the model's state dict (names, dtypes, shapes and values)."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def episode_versions(episodes: object) -> dict[str, str] | None:
    """Episode id -> content version (``content_digest``) of a mapping of episodes, the part
    of each entry's name that changes with the episode's data; None for other sources."""
    if not isinstance(episodes, Mapping):
        return None
    return {str(k): v.content_digest for k, v in episodes.items()
            if hasattr(v, "content_digest")}


def _digest(text: str, n: int) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:n]


def _checksum(rows: np.ndarray) -> str:
    return hashlib.sha256(memoryview(np.ascontiguousarray(rows)).cast("B")).hexdigest()


class FeatureStore:
    """Features of one (checkpoint, objective, projection) key. ``config``: the budget and the
    form (``store.max_gb``, ``store.min_free_mb``, ``store.form``; its ``root`` is unused);
    default: no cap, the recorder's reserve, plain."""

    def __init__(
        self,
        root: str | Path,
        checkpoint: str,
        objective: str,
        projection: ProjectionConfig,
        featurize: FeaturizeConfig,
        feature_dim: int,
        versions: Mapping[str, str] | None = None,
        config: StoreConfig | None = None,
    ) -> None:
        config = config or StoreConfig()
        if config.form not in FORMS:
            raise ValueError(f"store.form must be one of {FORMS}, got {config.form!r}")
        self.form, self.budget = config.form, StoreBudget.from_config(config)
        self.read_dtype = np.dtype(featurize.dtype)
        self.versions = dict(versions or {})  # episode id -> content version
        self.key = {
            "checkpoint": checkpoint,
            "objective": objective,
            "projection": {k: v for k, v in dataclasses.asdict(projection).items()
                           if k != "min_coverage"},  # a guard, not part of the features
            "noise": {"num_draws": featurize.num_draws, "seed": featurize.seed},
            "dtype": featurize.dtype,
            "feature_dim": int(feature_dim),
        }
        if self.form != "plain":  # plain keys keep the digests they had before forms
            self.key["form"] = self.form
        self.feature_dim = int(feature_dim)
        self.root = Path(root)
        self.path = self.root / _digest(json.dumps(self.key, sort_keys=True), 16)
        self._verified: dict[str, tuple[Any, ...]] = {}  # episode id -> file state checked
        self._held: set[str] = set()  # entries whose lock this store holds
        self._use_fd: int | None = None
        # An existing key is held open now; a new one is created by its first write, under the
        # budget: by then the caller's other stores hold their keys, so making room for this
        # one never evicts a key the same curation is about to read.
        self._hold(create=False)

    def _hold(self, create: bool) -> None:
        """Hold the key open (evictions skip it), checking its manifest; ``create``: make it,
        its directory, manifest and marks off the budget, if it does not exist."""
        if self._use_fd is not None:
            return
        try:
            if not create:
                self._use_fd = hold_key(self.path, create=False)
            else:
                with budget_lock(self.root):
                    if not (self.path / "manifest.json").exists():
                        make_room(self.root, 3 * BLOCK, self.budget,
                                  f"the new key {self.path.name}")
                    self._use_fd = hold_key(self.path)
            if self._use_fd is None:
                return
            for tmp in clean_temporaries(self.path):
                logger.info("removed %s, left by a writer that died", tmp)
            with locked(self.path / "manifest.lock"):
                self._check_manifest()
            touch_used(self.path)
        except OSError as exc:
            self.close()
            self._raise_full(exc, "its manifest")
            raise
        except ValueError:
            self.close()
            raise

    def close(self) -> None:
        """Mark the key used now and let it be evicted again (idempotent)."""
        fd, self._use_fd = getattr(self, "_use_fd", None), None
        if fd is not None:
            touch_used(self.path)
            os.close(fd)

    def __enter__(self) -> FeatureStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    def _check_manifest(self) -> None:
        manifest = self.path / "manifest.json"
        try:
            found = json.loads(manifest.read_text())
        except FileNotFoundError:
            found = None
        except (OSError, ValueError) as exc:  # written atomically: only a damaged disk
            logger.warning("feature store %s: unreadable manifest (%s); rewriting it",
                           self.path, exc)
            found = None
        if found is None:
            write_atomic(manifest, json.dumps(self.key, indent=1, sort_keys=True),
                         "store.manifest")
        elif found != self.key:
            raise ValueError(f"feature store {self.path} holds another key: {found}")

    def _raise_full(self, exc: OSError, what: str) -> None:
        if exc.errno in _FULL and not isinstance(exc, StoreFullError):  # budget's: as it is
            raise StoreFullError(exc.errno, (
                f"feature store {self.path}: no space left on the device writing {what} "
                f"({exc.strerror}); complete entries are kept: free space and run again"
            )) from exc

    def _file(self, episode_id: str, ext: str) -> Path:
        version = self.versions.get(episode_id)
        name = episode_id if version is None else f"{episode_id}\0{version}"
        return self.path / f"{_digest(name, 24)}{ext}"

    def _damaged(self, episode_id: str, why: str) -> None:
        self._verified.pop(episode_id, None)
        logger.warning("feature store %s: entry of episode %r is damaged (%s); it counts as "
                       "missing and is featurized again", self.path, episode_id, why)

    def _entry(self, episode_id: str) -> tuple[dict[str, Any], np.ndarray] | None:
        """The checked (sidecar, memory-mapped rows) of a complete entry, else None."""
        self._hold(create=False)  # a key another run created meanwhile: not evicted under us
        meta_path, npy = self._file(episode_id, ".json"), self._file(episode_id, ".npy")
        try:
            meta = json.loads(meta_path.read_bytes())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            return self._damaged(episode_id, f"unreadable {meta_path.name}: {exc}")
        if not isinstance(meta, dict) or "sha256" not in meta or not isinstance(
                meta.get("sample_ids"), list):
            return self._damaged(episode_id, f"{meta_path.name} has no checksum or sample ids")
        if (meta.get("episode_id"), meta.get("version")) != (
                episode_id, self.versions.get(episode_id)):
            return self._damaged(episode_id, f"{meta_path.name} names another episode")
        try:
            st = npy.stat()
            rows = np.load(npy, mmap_mode="r")
        except (OSError, ValueError) as exc:
            return self._damaged(episode_id, f"unreadable {npy.name}: {exc}")
        state = (st.st_ino, st.st_size, st.st_mtime_ns, meta["sha256"])
        if self._verified.get(episode_id) != state:
            shape = [len(meta["sample_ids"]), self.feature_dim]
            if list(rows.shape) != shape or str(rows.dtype) != meta.get("dtype"):
                return self._damaged(episode_id, f"{npy.name} holds {rows.dtype} "
                                     f"{list(rows.shape)}, expected {meta.get('dtype')} {shape}")
            if (self.form == "float16") != isinstance(meta.get("scale_exp"), int):
                return self._damaged(episode_id, f"{meta_path.name} is not of form {self.form}")
            if _checksum(rows) != meta["sha256"]:
                return self._damaged(episode_id, f"checksum of {npy.name} differs")
            self._verified[episode_id] = state
        return meta, rows

    def has(self, episode_id: str) -> bool:
        """True when the episode's entry is complete and intact (checksum verified)."""
        return self._entry(episode_id) is not None

    @contextlib.contextmanager
    def writing(self, episode_id: str) -> Iterator[bool]:
        """Hold the entry's lock (wait for another writer of it); yield whether it is complete
        now, e.g. written by another run meanwhile. :meth:`put` inside the block."""
        self._hold(create=True)
        with locked(self._file(episode_id, ".lock")):
            self._held.add(episode_id)
            try:
                yield self.has(episode_id)
            finally:
                self._held.discard(episode_id)

    def put(self, episode_id: str, sample_ids: Sequence[str], rows: np.ndarray) -> None:
        """Store one episode's (H_i, P) rows; the ``.json`` (with the checksum) written last
        marks completion. Takes the entry's lock unless :meth:`writing` holds it."""
        if rows.ndim != 2 or rows.shape != (len(sample_ids), self.feature_dim):
            raise ValueError(
                f"episode {episode_id!r}: rows of shape {rows.shape}, expected "
                f"({len(sample_ids)}, {self.feature_dim})"
            )
        _check_finite(rows, f"episode {episode_id!r}")
        if episode_id not in self._held:
            with self.writing(episode_id):
                return self.put(episode_id, sample_ids, rows)
        meta: dict[str, Any] = {"episode_id": episode_id,
                                "version": self.versions.get(episode_id),
                                "sample_ids": list(sample_ids)}
        if self.form == "float16":
            meta["scale_exp"], rows = _to_float16(rows)
        rows = np.ascontiguousarray(rows)
        meta.update(dtype=str(rows.dtype), sha256=_checksum(rows))
        sidecar = json.dumps(meta)
        # .npy (its header is under 1 kB) and .json, each a temporary first: all of it comes
        # off the budget before the first byte is written, under the root's lock
        need = allocated(rows.nbytes + 1024) + allocated(len(sidecar.encode()))
        what = f"episode {episode_id!r} ({rows.nbytes} bytes)"
        try:
            with budget_lock(self.root):
                for key in make_room(self.root, need, self.budget, what):
                    logger.info("feature store %s: evicted the least recently used key %s "
                                "to make room (%s)", self.root, key.name, self.budget.describe())
                write_atomic(self._file(episode_id, ".npy"),
                             lambda fh: np.save(_Writes(fh), rows), "store.npy")
                write_atomic(self._file(episode_id, ".json"), sidecar, "store.json")
                touch_used(self.path)
        except OSError as exc:
            self._raise_full(exc, what)
            raise
        self._verified.pop(episode_id, None)

    def rows(self, episode_id: str) -> np.ndarray:
        """The (H_i, P) rows of one episode (checksum verified): memory-mapped read-only
        (plain), or decoded into memory as ``featurize.dtype`` (float16 form)."""
        entry = self._entry(episode_id)
        if entry is None:
            raise KeyError(f"episode {episode_id!r} is not in feature store {self.path}")
        meta, rows = entry
        if self.form == "float16":
            return np.ldexp(rows.astype(self.read_dtype), meta["scale_exp"])
        return rows

    def sample_ids(self, episode_id: str) -> list[str]:
        entry = self._entry(episode_id)
        if entry is None:
            raise KeyError(f"episode {episode_id!r} is not in feature store {self.path}")
        return list(entry[0]["sample_ids"])

    def episode_ids(self) -> list[str]:
        """Ids of all episodes (of any version) with a readable sidecar, sorted."""
        ids = []
        for p in self.path.glob("*.json"):
            if p.name == "manifest.json":
                continue
            try:
                ids.append(json.loads(p.read_text())["episode_id"])
            except (OSError, ValueError, KeyError, TypeError):
                continue
        return sorted(ids)

    def summed(self, episode_ids: Sequence[str]) -> np.ndarray:
        """(n, P) float64 per-episode summed features Phi_i = sum_{z in xi_i} phi_z."""
        out = np.empty((len(episode_ids), self.feature_dim))
        for i, eid in enumerate(episode_ids):
            rows = self.rows(eid)
            _check_finite(rows, f"episode {eid!r} in {self.path}")
            out[i] = rows.sum(axis=0, dtype=np.float64)
        return out

    def num_rows(self, episode_ids: Sequence[str]) -> int:
        return sum(self.rows(eid).shape[0] for eid in episode_ids)

    def iter_blocks(self, episode_ids: Sequence[str], block_rows: int) -> Iterator[np.ndarray]:
        """Rows of G (episodes in the given order) in blocks of ``block_rows`` (last shorter)."""
        pending: list[np.ndarray] = []
        have = 0
        for eid in episode_ids:
            rows = self.rows(eid)
            _check_finite(rows, f"episode {eid!r} in {self.path}")
            start = 0
            while start < rows.shape[0]:
                take = min(block_rows - have, rows.shape[0] - start)
                pending.append(rows[start : start + take])
                have += take
                start += take
                if have == block_rows:
                    yield np.concatenate(pending)
                    pending, have = [], 0
        if pending:
            yield np.concatenate(pending)


def _to_float16(rows: np.ndarray) -> tuple[int, np.ndarray]:
    """(e, rows / 2^e as float16) with the largest magnitude below 2^15: a power of two scales
    exactly, and float16 (largest 65504) then neither overflows nor loses the small rows to
    its 2^-24 floor more than it must."""
    top = float(np.max(np.abs(rows))) if rows.size else 0.0
    exp = int(np.frexp(top)[1]) - 15 if top > 0 else 0  # top < 2^frexp exponent
    return exp, np.ldexp(rows, -exp).astype(np.float16)


def _check_finite(a: np.ndarray, what: str) -> None:
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))
        raise FloatingPointError(
            f"non-finite feature values (NaN/Inf) in {what}: {len(bad)} entries, first at "
            f"row {bad[0][0]}, column {bad[0][1]}"
        )
