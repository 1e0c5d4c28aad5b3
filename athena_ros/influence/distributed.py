"""The influence stages over several processes (torch.distributed) and on a device.

Featurization (Eq. 5) is per sample, so it shards by episode: the episode ids are sorted and
rank r of W takes ids r, r + W, r + 2W, ... (``shard``); every rank writes its episodes into
the one feature store, under the same keys one process would use. The Hessian stage needs
only sums over the rows of G: ``trace(G^T G)``, the sketches ``G^T (G Q)`` of Eq. 6's range
finder and, for the dense reference (Eq. 3), ``G^T G``. Each rank sums its shard's rows and a
``Reducer`` adds the partial sums over the ranks; ``Reducer`` itself is the single-process
identity, so ``rta.py`` and ``pipeline.py`` run the same code for one process or many.

Launch: ``torchrun --standalone --nproc-per-node N -m athena_ros.cli curate ...`` (see
``torchrun_command``); ``init_distributed`` joins the process group the launcher describes
through the ``WORLD_SIZE``/``RANK``/``MASTER_*`` environment (gloo on CPU, nccl on CUDA).
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Collection, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch is imported where used: the curation CLI's --help stays fast
    import torch

logger = logging.getLogger(__name__)


class Reducer:
    """One process: sums over ranks are the local sums (``TorchReducer`` for several)."""

    rank = 0
    world_size = 1

    def sum(self, a: np.ndarray) -> np.ndarray:
        """Element-wise sum of ``a`` over all ranks (float64)."""
        return np.asarray(a, dtype=np.float64)

    def broadcast(self, a: np.ndarray) -> np.ndarray:
        """Rank 0's ``a`` on every rank (same shape everywhere)."""
        return a

    def barrier(self) -> None:
        """Wait until every rank gets here."""


LOCAL = Reducer()


class TorchReducer(Reducer):
    """Sums over the ranks of an initialized ``torch.distributed`` process group."""

    def __init__(self, device: torch.device | None = None) -> None:
        import torch
        import torch.distributed as dist

        self._dist = dist
        self.rank = dist.get_rank()
        self.world_size = dist.get_world_size()
        # nccl reduces CUDA tensors only; gloo reduces CPU tensors
        self.device = device if dist.get_backend() == "nccl" else torch.device("cpu")

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        import torch

        return torch.tensor(np.asarray(a, dtype=np.float64), device=self.device)  # a copy

    def sum(self, a: np.ndarray) -> np.ndarray:
        t = self._tensor(a)
        self._dist.all_reduce(t, op=self._dist.ReduceOp.SUM)
        return t.cpu().numpy()

    def broadcast(self, a: np.ndarray) -> np.ndarray:
        t = self._tensor(a)
        self._dist.broadcast(t, src=0)
        return t.cpu().numpy().astype(np.asarray(a).dtype, copy=False)

    def barrier(self) -> None:
        self._dist.barrier()


def shard(ids: Sequence[str], rank: int, world_size: int) -> list[str]:
    """Rank ``rank``'s episodes: every ``world_size``-th of the sorted ids, from ``rank``."""
    return sorted(ids)[rank::world_size]


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``cpu`` or ``cuda``/``cuda:N``; ``cuda`` under a launcher is ``cuda:LOCAL_RANK``.

    Asking for CUDA without an available CUDA device is an error that says what torch sees.
    """
    import torch
    if name == "cpu":
        return torch.device("cpu")
    if not name.startswith("cuda"):
        raise ValueError(f"unknown device {name!r}; expected 'cpu', 'cuda' or 'cuda:N'")
    if not torch.cuda.is_available():
        raise ValueError(
            f"device {name!r} asked for, but torch {torch.__version__} sees no CUDA device "
            f"(built with CUDA {torch.version.cuda or 'none'}); use --device cpu or run on a "
            "machine with a GPU and a CUDA build of torch"
        )
    dev = torch.device(name if ":" in name else f"cuda:{local_rank}")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"device {dev} asked for, but only {torch.cuda.device_count()} "
                         "CUDA device(s) are visible")
    return dev


def compute_device(dev: torch.device) -> torch.device | None:
    """The ``device`` argument of ``rta``: None (numpy on the host) for the CPU."""
    return None if dev.type == "cpu" else dev


def launched() -> bool:
    """True inside a process started by torchrun with more than one rank."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def init_distributed(device_name: str = "cpu") -> tuple[Reducer, torch.device]:
    """Join torchrun's process group (gloo, or nccl for CUDA); one process: ``LOCAL``.

    Returns the reducer and this rank's device.
    """
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_name, local_rank)
    if not launched():
        return LOCAL, device
    import torch
    import torch.distributed as dist

    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend)
    reducer = TorchReducer(device)
    logger.info("rank %d of %d (%s, device %s)", reducer.rank, reducer.world_size,
                dist.get_backend(), device)
    return reducer, device


def torchrun_command(nproc: int, module: str, args: Sequence[str]) -> list[str]:
    """``torchrun --standalone --nproc-per-node N -m MODULE ARGS`` (torch's own entry point,
    run by this interpreter), rendezvous on 127.0.0.1 only."""
    if nproc < 1:
        raise ValueError(f"--nproc must be at least 1, got {nproc}")
    return [sys.executable, "-m", "torch.distributed.run", "--standalone",
            f"--nproc-per-node={nproc}", "--local-addr=127.0.0.1", "-m", module, *args]


def torchrun_env() -> dict[str, str]:
    """The environment of a torchrun launch: loopback only, one torch thread per rank unless
    ``OMP_NUM_THREADS`` is set."""
    env = dict(os.environ)
    env.update(MASTER_ADDR="127.0.0.1", GLOO_SOCKET_IFNAME=env.get("GLOO_SOCKET_IFNAME", "lo"))
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _own(ids: Sequence[str], only: Collection[str] | None) -> list[int]:
    return [k for k, e in enumerate(ids) if only is None or e in only]


def check_index(store, ids: Sequence[str], only: Collection[str] | None,
                reducer: Reducer) -> None:
    """After featurization: every episode of ``ids`` is complete in ``store`` (a
    ``FeatureStore``) and its rows add up to what the ranks wrote (their row counts summed).

    Fails alike on every rank, e.g. when the ranks do not share the store's file system.
    """
    reducer.barrier()
    wrote = sum(store.rows(ids[k]).shape[0] for k in _own(ids, only))
    total = int(reducer.sum(np.array([wrote]))[0])
    absent = [e for e in ids if not store.has(e)]
    if absent:
        raise RuntimeError(
            f"feature store {store.path} lacks {len(absent)} of {len(ids)} episodes after "
            f"featurization (e.g. {absent[0]!r}); every rank must see the same store root"
        )
    found = sum(store.rows(e).shape[0] for e in ids)
    if found != total:
        raise RuntimeError(f"feature store {store.path} holds {found} rows for these episodes, "
                           f"the ranks wrote {total}")
    if reducer.rank == 0:
        logger.info("feature store %s: %d episodes, %d rows from %d rank(s)", store.path,
                    len(ids), found, reducer.world_size)


def summed_features(store, ids: Sequence[str], only: Collection[str] | None,
                    reducer: Reducer) -> np.ndarray:
    """(n, P) per-episode summed features ``Phi_i`` of ``ids`` in order; each rank sums its own
    episodes and the rest are zeros before the all-reduce, so the result is exact."""
    own = _own(ids, only)
    out = np.zeros((len(ids), store.feature_dim))
    if own:
        out[own] = store.summed([ids[k] for k in own])
    return reducer.sum(out)


def finish() -> None:
    """Leave the process group ``init_distributed`` joined (no-op for one process)."""
    if launched():
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()
