"""The one entry point of a curation, :func:`run_curation`, and its torchrun launcher.

``athena-ros curate`` and the curator node both call :func:`run_curation` with a
:class:`~athena_ros.curation.request.CurationRequest`; it owns the launcher choice. With
``launcher: torchrun`` it writes the request and the influence config as one JSON file, starts
``torchrun --standalone --nproc-per-node N -m athena_ros.curation.launch JOB OUT`` on the
loopback interface, and reads the outcome rank 0 wrote; every rank reads the same request as
data (no command line to re-parse, no config to reload). Each rank featurizes its shard of the
episodes into the shared feature store; the Hessian stage is all-reduced
(``athena_ros.influence.distributed``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from athena_ros import progress
from athena_ros.curation.job import CurationError, CurationOutcome, curate
from athena_ros.curation.report_files import write_files, write_report
from athena_ros.curation.request import CurationRequest
from athena_ros.influence import distributed
from athena_ros.influence.config import InfluenceConfig
from athena_ros.influence.timesteps import Timesteps

log = logging.getLogger(__name__)

#: The default influence config, read when present in the working directory.
DEFAULT_CONFIG = Path("config/influence.yaml")


@dataclass
class CurationRun:
    """A finished curation: its outcome and the report files (``json``, ``scores_png``,
    ``kept_png``; ``json`` is ``out`` when the request names a JSON file)."""

    outcome: CurationOutcome
    report: dict[str, Path]


def load_config(path: Path | str | None, fallback: Path | None = DEFAULT_CONFIG
                ) -> InfluenceConfig:
    """The influence config at ``path``; without one ``fallback`` when that file exists, else
    the shipped config/influence.yaml. A file overlays the shipped config (its keys replace
    the shipped ones; InfluenceConfig.from_yaml)."""
    if not path and fallback is not None and fallback.is_file():
        path = fallback
    return InfluenceConfig.from_yaml(path) if path else InfluenceConfig.shipped()


def with_device(config: InfluenceConfig, device: str | None) -> InfluenceConfig:
    """``config`` with ``runtime.device`` set to ``device`` when one is given."""
    if not device:
        return config
    return dataclasses.replace(config, runtime=dataclasses.replace(config.runtime, device=device))


def run_curation(request: CurationRequest, config: InfluenceConfig) -> CurationRun | None:
    """Run ``request`` in this process or as torchrun ranks, and write its report.

    Raises :class:`CurationError` (or ``ValueError``) with the reason. Inside ranks that
    torchrun started around this process, every rank curates and rank 0 alone writes the
    report; the others return None.
    """
    request.check()
    config = with_device(config, request.device)
    if request.launcher == "torchrun" and not distributed.launched():
        outcome = curate_torchrun(request, config)
    else:
        reducer, _ = distributed.init_distributed(config.runtime.device)
        try:
            outcome = _curate(request, config, reducer)
        finally:
            distributed.finish()
        if reducer.rank != 0:
            return None
    report = write_report(outcome, request.report_dir())
    if request.export:
        from athena_ros.curation.export import export_outcome

        report["export"] = export_outcome(outcome, request.export, request.export_to or
                                          request.report_dir() / f"export_{request.export}",
                                          request.checkpoint)
    if request.out is not None and request.out.suffix == ".json":
        out = request.out
        write_files(out.with_name(f".{out.name}.lock"),
                    [(out, json.dumps(outcome.to_dict(), indent=2))])
        report["json"] = request.out
    return CurationRun(outcome, report)


def _curate(request: CurationRequest, config: InfluenceConfig,
            reducer: distributed.Reducer = distributed.LOCAL) -> CurationOutcome:
    from athena_ros.episodes.source import resolve_mapping

    r = request
    mapping, spec = resolve_mapping(r.bags, r.mapping)
    return curate(r.bags, r.method, r.ratio, r.checkpoint, config, r.min_rollouts,
                  mapping, r.task, r.adapter, exclude_flagged=r.exclude_flagged,
                  reducer=reducer, report=r.report_dir(), cache_dir=r.cache_dir,
                  mapping_spec=spec, granularity=r.granularity, segment=r.segment_params())


def rank_job(request: CurationRequest, config: InfluenceConfig) -> dict:
    """What every rank reads: the request and the config (its device already chosen)."""
    return {"request": request.to_dict(), "config": dataclasses.asdict(config)}


def curate_torchrun(request: CurationRequest, config: InfluenceConfig) -> CurationOutcome:
    """Run ``request`` as ``request.nproc`` torchrun ranks; the outcome rank 0 wrote.

    The ranks' output goes to this process's stdout/stderr.
    """
    nproc = request.nproc
    with tempfile.TemporaryDirectory(prefix="athena_torchrun_") as tmp:
        job, out = Path(tmp) / "job.json", Path(tmp) / "outcome.json"
        job.write_text(json.dumps(rank_job(request, config)), encoding="utf8")
        cmd = distributed.torchrun_command(nproc, __name__, [str(job), str(out)])
        log.info("launching %d ranks: %s", nproc, " ".join(cmd))
        try:
            quiet = {} if progress.enabled() else {"ATHENA_NO_PROGRESS": "1"}  # as this process
            proc = subprocess.run(cmd, env={**distributed.torchrun_env(), **quiet}, check=False)
        except OSError as exc:
            raise CurationError(f"cannot start torchrun: {exc}") from None
        if proc.returncode != 0:
            raise CurationError(
                f"torchrun curation with {nproc} ranks failed (exit {proc.returncode}); the "
                "ranks' messages are above")
        try:
            outcome = CurationOutcome.from_dict(json.loads(out.read_text(encoding="utf8")))
            if _timesteps_file(out).is_file():  # arrays beside the JSON, as rank 0 wrote them
                outcome.timestep_data = Timesteps.load(_timesteps_file(out))
            return outcome
        except (OSError, ValueError, TypeError) as exc:
            raise CurationError(f"torchrun curation wrote no readable outcome {out}: {exc}"
                                ) from None


def rank_main(job_path: str, out_path: str) -> int:
    """One torchrun rank: curate the job's request; rank 0 writes the outcome to ``out_path``."""
    import torch

    torch.set_num_threads(1)  # one thread per rank: the ranks share the machine's cores
    rank = int(os.environ.get("RANK", "0"))
    logging.basicConfig(level=logging.INFO if rank == 0 else logging.WARNING,
                        format=f"%(levelname)s [rank {rank}] %(name)s: %(message)s")
    job = json.loads(Path(job_path).read_text(encoding="utf8"))
    request = CurationRequest.from_dict(job["request"])
    config = InfluenceConfig.from_dict(job["config"])
    reducer, _ = distributed.init_distributed(config.runtime.device)
    try:
        outcome = _curate(request, config, reducer)
    except (CurationError, ValueError) as exc:
        print(f"curation rank {rank}: {exc}", file=sys.stderr)
        return 1
    finally:
        distributed.finish()
    if reducer.rank == 0:
        Path(out_path).write_text(json.dumps(outcome.to_dict()), encoding="utf8")
        if outcome.timestep_data is not None:
            outcome.timestep_data.save(_timesteps_file(Path(out_path)))
    return 0


def _timesteps_file(outcome_json: Path) -> Path:
    """Where a rank hands the per-timestep contributions beside its outcome JSON."""
    return outcome_json.with_name(outcome_json.stem + "_timesteps.npz")


if __name__ == "__main__":
    sys.exit(rank_main(*sys.argv[1:3]))
