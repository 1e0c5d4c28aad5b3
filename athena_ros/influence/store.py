"""On-disk feature store: per-episode, per-sample projected gradients (rows of G).

Layout: ``<root>/<key digest>/manifest.json`` plus, per finished episode, ``<h>.npy``
(H_i x P rows) and ``<h>.json`` (episode id, sample ids), ``h`` a hash of the episode id and
its content version (e.g. :attr:`athena_ros.episodes.Episode.content_digest`, which covers the
dataset and the data): a changed episode gets other files and is featurized again. The
key is (checkpoint hash, objective, projection config, noise config, P): a changed checkpoint
or config lands in a different directory, so stale features are never reused. Files are
written to a temporary name and renamed, the ``.json`` last, so an interrupted run leaves only
complete episodes and resumes where it stopped. Reading streams row blocks from memory-mapped
files, so memory stays bounded by the block size.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from .config import FeaturizeConfig, ProjectionConfig

logger = logging.getLogger(__name__)


def checkpoint_hash(model: torch.nn.Module) -> str:
    """SHA-256 over the model's state dict (names, dtypes, shapes and values)."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _digest(text: str, n: int) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:n]


class FeatureStore:
    """Features of one (checkpoint, objective, projection) key."""

    def __init__(
        self,
        root: str | Path,
        checkpoint: str,
        objective: str,
        projection: ProjectionConfig,
        featurize: FeaturizeConfig,
        feature_dim: int,
        versions: Mapping[str, str] | None = None,
    ) -> None:
        self.versions = dict(versions or {})  # episode id -> content version
        self.key = {
            "checkpoint": checkpoint,
            "objective": objective,
            "projection": dataclasses.asdict(projection),
            "noise": {"num_draws": featurize.num_draws, "seed": featurize.seed},
            "dtype": featurize.dtype,
            "feature_dim": int(feature_dim),
        }
        self.feature_dim = int(feature_dim)
        self.path = Path(root) / _digest(json.dumps(self.key, sort_keys=True), 16)
        self.path.mkdir(parents=True, exist_ok=True)
        manifest = self.path / "manifest.json"
        if manifest.exists():
            found = json.loads(manifest.read_text())
            if found != self.key:
                raise ValueError(f"feature store {self.path} holds another key: {found}")
        else:
            _atomic_write(manifest, json.dumps(self.key, indent=1, sort_keys=True).encode())

    def _file(self, episode_id: str, ext: str) -> Path:
        version = self.versions.get(episode_id)
        name = episode_id if version is None else f"{episode_id}\0{version}"
        return self.path / f"{_digest(name, 24)}{ext}"

    def has(self, episode_id: str) -> bool:
        """True when the episode was completely written."""
        return self._file(episode_id, ".json").exists()

    def put(self, episode_id: str, sample_ids: Sequence[str], rows: np.ndarray) -> None:
        """Store one episode's (H_i, P) rows; the ``.json`` written last marks completion."""
        if rows.ndim != 2 or rows.shape != (len(sample_ids), self.feature_dim):
            raise ValueError(
                f"episode {episode_id!r}: rows of shape {rows.shape}, expected "
                f"({len(sample_ids)}, {self.feature_dim})"
            )
        _check_finite(rows, f"episode {episode_id!r}")
        npy = self._file(episode_id, ".npy")
        tmp = npy.with_suffix(".npy.tmp")
        with open(tmp, "wb") as fh:
            np.save(fh, rows)
        os.replace(tmp, npy)
        meta = {"episode_id": episode_id, "version": self.versions.get(episode_id),
                "sample_ids": list(sample_ids)}
        _atomic_write(self._file(episode_id, ".json"), json.dumps(meta).encode())

    def rows(self, episode_id: str) -> np.ndarray:
        """The (H_i, P) rows of one episode, memory-mapped read-only."""
        if not self.has(episode_id):
            raise KeyError(f"episode {episode_id!r} is not in feature store {self.path}")
        return np.load(self._file(episode_id, ".npy"), mmap_mode="r")

    def sample_ids(self, episode_id: str) -> list[str]:
        return json.loads(self._file(episode_id, ".json").read_text())["sample_ids"]

    def episode_ids(self) -> list[str]:
        """Ids of all complete episodes (of any version), sorted."""
        return sorted(json.loads(p.read_text())["episode_id"] for p in self.path.glob("*.json")
                      if p.name != "manifest.json")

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


def _check_finite(a: np.ndarray, what: str) -> None:
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))
        raise FloatingPointError(
            f"non-finite feature values (NaN/Inf) in {what}: {len(bad)} entries, first at "
            f"row {bad[0][0]}, column {bad[0][1]}"
        )


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
