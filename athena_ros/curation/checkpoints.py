"""Which checkpoint a curation scores with: its content id and the observations it needs."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

from athena_ros.curation.usable import CurationError
from athena_ros.episodes.mapping import TopicMapping
from athena_ros.episodes.observation import ObservationSpec, camera_name, spec_mismatch


def checkpoint_id(checkpoint: Path) -> str:
    """Content hash of a checkpoint (first 16 hex digits of SHA-256): of ``weights.pt`` in our
    checkpoint directories; of the file itself, or of every file of a directory without
    ``weights.pt`` (names and bytes, sorted), for a plug-in's checkpoint."""
    checkpoint = Path(checkpoint)
    weights = checkpoint / "weights.pt"
    try:
        if checkpoint.is_file():
            return hashlib.sha256(checkpoint.read_bytes()).hexdigest()[:16]
        if checkpoint.is_dir() and not weights.exists():
            digest = hashlib.sha256()
            for f in sorted(p for p in checkpoint.rglob("*") if p.is_file()):
                digest.update(str(f.relative_to(checkpoint)).encode() + b"\0")
                digest.update(hashlib.sha256(f.read_bytes()).digest())
            return digest.hexdigest()[:16]
        return hashlib.sha256(weights.read_bytes()).hexdigest()[:16]
    except OSError as exc:
        raise CurationError(
            f"checkpoint {checkpoint}: cannot read {weights} ({exc.strerror}); train one with "
            "`athena-ros train --bags DIR --out CKPT`"
        ) from None


def checkpoint_spec(checkpoint: Path, mapping: TopicMapping) -> ObservationSpec:
    """The checkpoint's observation spec, refused (both specs printed) when ``mapping``
    cannot provide it: a camera or the object pose it does not map."""
    from athena_ros.policy.checkpoint import CheckpointError, read_spec

    checkpoint_id(checkpoint)  # a missing checkpoint is named with the way to train one
    try:
        spec = read_spec(checkpoint)
    except CheckpointError as exc:
        raise CurationError(f"checkpoint {checkpoint}: {exc}") from None
    cameras = tuple(c for c in spec.cameras if c in {camera_name(t) for t in mapping.cameras})
    provided = dataclasses.replace(
        spec, cameras=cameras, object_pose=spec.object_pose and bool(mapping.object_pose))
    if not provided.same_inputs(spec):
        raise CurationError(spec_mismatch(spec, provided, f"checkpoint {checkpoint}") +
                            f" (mapping {mapping.name})")
    return spec
