"""A curation job over several processes: ``torchrun`` running ``athena-ros curate``.

``athena-ros curate --launcher torchrun --nproc N`` and the curator node (parameters
``launcher``, ``nproc``) both call :func:`curate_torchrun`: it starts
``torchrun --standalone --nproc-per-node N -m athena_ros.cli curate ... --out JSON`` on the
loopback interface, waits, and reads the outcome rank 0 wrote. Each rank featurizes its shard
of the episodes into the shared feature store; the Hessian stage is all-reduced
(``athena_ros.influence.distributed``).
"""

from __future__ import annotations

import json
import logging
import subprocess
import tempfile
from pathlib import Path

from athena_ros.curation.job import CurationError, CurationOutcome
from athena_ros.influence.distributed import torchrun_command, torchrun_env

log = logging.getLogger(__name__)


def curate_args(
    bags: Path | str,
    method: str,
    ratio: float,
    checkpoint: Path | str | None = None,
    config: Path | str | None = None,
    min_rollouts: int = 2,
    mapping: Path | str | None = None,
    task: str | None = None,
    device: str | None = None,
    adapter: str | None = None,
    exclude_flagged: bool = False,
) -> list[str]:
    """The ``athena-ros curate`` arguments of one job (without ``--out``)."""
    args = ["--bags", str(bags), "--method", method, "--ratio", repr(float(ratio)),
            "--min-rollouts", str(int(min_rollouts))]
    for flag, value in (("--checkpoint", checkpoint), ("--config", config),
                        ("--mapping", mapping), ("--task", task), ("--device", device),
                        ("--adapter", adapter)):
        if value:
            args += [flag, str(value)]
    return args + (["--exclude-flagged"] if exclude_flagged else [])


def curate_torchrun(nproc: int, args: list[str], out: Path | str | None = None
                    ) -> CurationOutcome:
    """Run ``athena-ros curate ARGS`` as ``nproc`` torchrun ranks; the outcome rank 0 wrote.

    The ranks' output goes to this process's stdout/stderr.
    """
    with tempfile.TemporaryDirectory(prefix="athena_torchrun_") as tmp:
        path = Path(out) if out else Path(tmp) / "outcome.json"
        cmd = torchrun_command(nproc, "athena_ros.cli", ["curate", *args, "--out", str(path)])
        log.info("launching %d ranks: %s", nproc, " ".join(cmd))
        try:
            proc = subprocess.run(cmd, env=torchrun_env(), check=False)
        except OSError as exc:
            raise CurationError(f"cannot start torchrun: {exc}") from None
        if proc.returncode != 0:
            raise CurationError(
                f"torchrun curation with {nproc} ranks failed (exit {proc.returncode}); the "
                "ranks' messages are above")
        try:
            return CurationOutcome.from_dict(json.loads(path.read_text(encoding="utf8")))
        except (OSError, ValueError, TypeError) as exc:
            raise CurationError(f"torchrun curation wrote no readable outcome {path}: {exc}"
                                ) from None
