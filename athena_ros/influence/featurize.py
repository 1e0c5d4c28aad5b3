"""Kronecker-compressed per-sample gradient featurization (Eq. 5, App. A.2, after LoGRA).

For a projected ``nn.Linear`` layer with input activations x (d_in, augmented by a constant 1
when the layer has a bias, so the bias gradient is covered too) and back-propagated errors
delta (d_out), the per-sample weight gradient is ``sum_t delta_t x_t^T`` over tokens t and the
M (tau, eps) draws. Its projection with ``Omega = P_in ⊗ P_out`` is computed from projected
factors only::

    phi^l = vec( P_out^T (sum_t delta_t x_t^T) P_in ) = sum_t (P_in^T x_t) ⊗ (P_out^T delta_t)

and the layer blocks are concatenated into ``phi in R^P``, ``P = L * k_in * k_out``. Feature
index ``a * k_out + c`` pairs column a of P_in with column c of P_out (the column-major
``vec`` of App. A.2). The D-dimensional gradient is never formed: a forward hook projects x,
and ``torch.autograd.grad`` of the summed per-sample objective with respect to the layer
outputs yields delta (weight gradients are not computed at all).

``nn.Conv1d`` / ``nn.Conv2d`` layers (groups 1) are covered the same way (LoGRA's treatment of
convolutions): the per-sample weight gradient is ``sum_p delta_p u_p^T`` over output positions
p, with ``u_p`` the unfolded input patch (C_in * kernel entries, the order of
``weight.reshape(C_out, -1)``). ``P_in^T u_p`` is itself a convolution of the input with
``P_in`` reshaped to k_in kernels, so the patches are never unfolded; output positions play
the role of tokens. ``nn.Embedding`` is a linear layer on one-hot inputs (``P_in^T x`` is a
row of P_in) and ``nn.MultiheadAttention`` four linear layers, its q/k/v input projections and
``out_proj``, which it applies functionally: for the pass it runs a functionally identical
forward that calls them as modules (``influence.attention``). ``influence.layers`` has the
layer kinds; ``influence.coverage`` the share of parameters they hold.

A layer that cannot be projected (applied functionally, or weights shared or tied, so that its
features would not be its projected gradient) is found by :meth:`KroneckerFeaturizer.check`,
which compares the batch-summed features with ``P_out^T G P_in`` of the exact gradient G, and
excluded with a warning naming it.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from athena_ros.progress import bar

from .adapter import OBJECTIVES, InfluenceAdapter, Sample, draw_noise, objective_fn
from .attention import ProjectionSlice, linear_attention, unsupported
from .config import FeaturizeConfig, ProjectionConfig
from .coverage import coverage_report, log_report
from .layers import (  # noqa: F401 - re-exported: the featurizer's public names
    PROJECTABLE,
    ProjectedLayer,
    coverage,
    kind_of,
    layer_dims,
    make_projections,
    select_layers,
    sources,
)
from .store import FeatureStore

logger = logging.getLogger(__name__)


def _attention_swaps(model: torch.nn.Module, layers: Sequence[ProjectedLayer]
                     ) -> dict[torch.nn.MultiheadAttention, tuple[ProjectionSlice, ...]]:
    """Every swappable attention module of ``model`` with its q/k/v projection modules: the
    projected layers' own (their hooks) and fresh ones for those not projected."""
    mine = {(id(layer.module._mha), layer.module.which): layer.module for layer in layers
            if isinstance(layer.module, ProjectionSlice)}
    return {m: tuple(mine.get((id(m), i)) or ProjectionSlice(m, i) for i in range(3))
            for m in model.modules()
            if isinstance(m, torch.nn.MultiheadAttention) and not unsupported(m)}


@dataclass
class _Pass:
    """One forward and backward pass: each layer's (P_in^T x, output) records, the errors at
    the recorded outputs, and (when verifying) the gradients of the source parameters."""

    records: list[list[tuple[torch.Tensor, torch.Tensor]]]
    output_grads: Sequence[torch.Tensor | None]
    param_grads: dict[int, torch.Tensor]
    silent: list[str]
    errors: dict[str, str]  # layer -> why its input could not be projected (verifying only)


class KroneckerFeaturizer:
    """Per-sample projected gradients phi (Eq. 5) of an adapter's objectives.

    ``report`` is the coverage of the model (``influence.coverage``), logged at construction;
    :meth:`check` excludes, with a warning naming them, the layers whose features are not the
    projection of their exact gradient (applied functionally, weights shared or tied)."""

    def __init__(self, model: torch.nn.Module, cfg: ProjectionConfig) -> None:
        self.model = model
        self.cfg = cfg
        self.excluded: dict[str, str] = {}
        self.layers = make_projections(model, cfg, self.excluded)
        self._update()

    def _update(self) -> None:
        self.attention = _attention_swaps(self.model, self.layers)
        self.feature_dim = sum(layer.feature_dim for layer in self.layers)
        self.report = coverage_report(self.model, self.layers, self.excluded,
                                      self.cfg.min_coverage)
        log_report(self.report, logger)

    def check(self, adapter: InfluenceAdapter, samples: Sequence[Sample], num_draws: int,
              seed: int) -> dict[str, str]:
        """Exclude the layers that cannot be projected, judged on ``samples`` for both
        objectives against the exact counterparts: each sample alone, a layer must be called as
        a module and its features must equal ``P_out^T G P_in`` of its autograd gradient G (not
        so when its weights are applied functionally, shared or tied); in a batch, each
        sample's alone (not so when the batch shares its input, such as learned queries).
        Returns layer -> reason of those excluded (the report updated, logged). A sample with
        non-finite features judges none (none finite: FloatingPointError; none left: ValueError)."""
        bad: dict[str, str] = {}
        for objective in OBJECTIVES:
            finite, singles = [], []  # the samples that judge, and their one-sample features
            for sample in samples:
                p = self._pass(adapter, [sample], objective, num_draws, seed, None, verify=True)
                one = self._accumulate(p, 1)
                if not all(bool(torch.isfinite(a).all()) for a in one):
                    continue  # overflowing gradients judge no layer; that episode fails, named
                bad = {**self._mismatches(p, objective), **bad}  # the first reason stays
                finite.append(sample)
                singles.append(one)
            if not finite:
                raise FloatingPointError(f"no probe sample has finite {objective} features")
            if len(finite) > 1:
                p = self._pass(adapter, finite, objective, num_draws, seed, None, verify=True)
                batch = self._accumulate(p, len(finite))
                for i, layer in enumerate(self.layers):
                    ref = torch.cat([one[i] for one in singles])
                    if layer.name not in bad and (layer.name in p.errors or not _close(
                            batch[i], ref)):
                        bad[layer.name] = (
                            f"in a batch its {objective} features differ from each sample's "
                            "alone: its input is shared by the batch (e.g. learned queries or "
                            "positions computed once for all samples) or samples interact"
                            + (f" ({p.errors[layer.name]})" if layer.name in p.errors else ""))
        if bad:
            keep = [layer for layer in self.layers if layer.name not in bad]
            if not keep:
                raise ValueError(f"no layer of {type(self.model).__name__} can be projected: "
                                 f"{bad}")
            self.layers = keep
            self.excluded.update(bad)
            self._update()
        return bad

    def _mismatches(self, p: _Pass, objective: str) -> dict[str, str]:
        """Layers of a one-sample verifying pass whose features are not its projected exact
        gradient, with the reason."""
        bad = {name: f"not called as a module during {objective} (weights applied "
                     "functionally)" for name in p.silent}
        bad.update({name: f"its input is not per-sample: {err}" for name, err in p.errors.items()})
        for layer, acc in zip(self.layers, self._accumulate(p, 1), strict=True):
            if layer.name in bad:
                continue
            ref = layer.p_out.T @ layer.gradient_matrix(_zeros_for(layer, p.param_grads)) \
                @ layer.p_in
            ours = acc.sum(0).T
            err = float((ours - ref).norm())
            scale = float(ref.norm() + ours.norm())
            if err > 1e-3 * scale + 1e-30:
                bad[layer.name] = (
                    f"its {objective} features are not its projected gradient (relative error "
                    f"{err / scale:.2g}): its weights are also used outside its module call "
                    "(shared, tied or applied functionally)")
        return bad

    def _pass(self, adapter: InfluenceAdapter, samples: Sequence[Sample], objective: str,
              num_draws: int, seed: int,
              noise: tuple[torch.Tensor, torch.Tensor] | None, verify: bool) -> _Pass:
        fn = objective_fn(adapter, objective)
        w = self.layers[0].module.weight
        batch = {k: v.to(w.device) for k, v in adapter.collate(samples).items()}
        tau, eps = noise if noise is not None else draw_noise(
            [s.sample_id for s in samples], num_draws, tuple(adapter.noise_shape), seed,
            dtype=w.dtype, device=w.device,
        )
        b = len(samples)
        records: list[list[tuple[torch.Tensor, torch.Tensor]]] = [[] for _ in self.layers]

        errors: dict[str, str] = {}

        def hook(idx: int):
            def fwd(module: torch.nn.Module, inputs: tuple[Any, ...], output: torch.Tensor):
                try:
                    xp = self.layers[idx].project_input(inputs[0].detach(), b)
                except ValueError as exc:
                    if not verify:
                        raise
                    errors[self.layers[idx].name] = str(exc)
                    return
                records[idx].append((xp, output))

            return fwd

        was_training = self.model.training
        params = list({id(p): p for layer in self.layers
                       for p, _ in sources(layer.module)}.values())
        frozen = [p for p in params if not p.requires_grad]
        handles = [
            layer.module.register_forward_hook(hook(i)) for i, layer in enumerate(self.layers)
        ]
        try:
            self.model.eval()
            for p in frozen:
                p.requires_grad_(True)
            with torch.enable_grad(), linear_attention(self.attention):
                values = fn(batch, tau, eps)
                if values.shape != (b,):
                    raise ValueError(
                        f"{objective} returned shape {tuple(values.shape)}; expected ({b},)"
                    )
                silent = [self.layers[i].name for i, r in enumerate(records)
                          if not r and self.layers[i].name not in errors]
                if silent and not verify:
                    raise ValueError(
                        f"projected layer(s) {silent} were not called as modules during "
                        f"{objective} (e.g. weights used functionally); the curation excludes "
                        "such layers itself (KroneckerFeaturizer.check), or name them in "
                        "projection.exclude of the influence config"
                    )
                outputs = [out for rec in records for _, out in rec]
                wrt = outputs + (params if verify else [])
                grads = torch.autograd.grad(values.sum(), wrt, allow_unused=True)
        finally:
            for h in handles:
                h.remove()
            for p in frozen:
                p.requires_grad_(False)
            self.model.train(was_training)
        param_grads = {id(p): g for p, g in zip(params, grads[len(outputs):], strict=False)
                       if g is not None} if verify else {}
        return _Pass(records, grads[:len(outputs)], param_grads, silent, errors)

    def _accumulate(self, p: _Pass, b: int) -> list[torch.Tensor]:
        """(B, k_in, k_out) per layer: sum over tokens and calls of (P_in^T x) (P_out^T delta)^T."""
        out = []
        it = iter(p.output_grads)
        for layer, rec in zip(self.layers, p.records, strict=True):
            acc = torch.zeros(b, layer.p_in.shape[1], layer.p_out.shape[1],
                              dtype=layer.p_in.dtype, device=layer.p_in.device)
            for xp, _ in rec:
                g = next(it)
                if g is not None:
                    dp = layer.output_error(g, b) @ layer.p_out
                    acc += torch.einsum("bti,bto->bio", xp, dp)
            out.append(acc)
        return out

    def features(
        self,
        adapter: InfluenceAdapter,
        samples: Sequence[Sample],
        objective: str,
        num_draws: int,
        seed: int,
        noise: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """(B, P) features of ``samples`` for ``objective``, noise drawn by ``draw_noise``.

        All M draws of the batch go through the model in one pass (B * M rows, each sample's
        draws contiguous). ``noise``: explicit ``(tau (B, M), eps (B, M, ...))`` instead; the
        feature is the gradient of the mean over the draws, so it is the mean of the features
        of any split of the draws into equal parts. Attention modules run with their
        projections as modules (``influence.attention``) for the pass."""
        b = len(samples)
        p = self._pass(adapter, samples, objective, num_draws, seed, noise, verify=False)
        out = torch.cat([acc.reshape(b, -1) for acc in self._accumulate(p, b)], dim=1)
        if not torch.isfinite(out).all():
            bad = [s.sample_id for s, ok in zip(samples, torch.isfinite(out).all(1), strict=True)
                   if not ok]
            raise FloatingPointError(f"non-finite {objective} features for samples {bad[:5]}")
        return out


def _close(ours: torch.Tensor, ref: torch.Tensor, rtol: float = 1e-3) -> bool:
    """Equal up to float rounding: ``||ours - ref|| <= rtol (||ours|| + ||ref||)``, per sample
    (a token assigned to another sample changes its sample's block by its own size)."""
    err = (ours - ref).flatten(1).norm(dim=1)
    scale = ours.flatten(1).norm(dim=1) + ref.flatten(1).norm(dim=1)
    return bool((err <= rtol * scale + 1e-30).all())


def _zeros_for(layer: ProjectedLayer, grads: dict[int, torch.Tensor]) -> dict[int, torch.Tensor]:
    """``grads`` with zeros for the layer's source parameters autograd found unused."""
    return {**{id(p): torch.zeros_like(p) for p, _ in sources(layer.module)}, **grads}


def probe_samples(adapter: InfluenceAdapter, episodes: EpisodeSource, n: int
                  ) -> tuple[list[Sample], EpisodeSource]:
    """Up to ``n`` samples of the first episode that has any (for :meth:`check`), and the
    source to use from then on (an iterator's first item is put back)."""
    if isinstance(episodes, Mapping):
        for ep in list(episodes.values())[:8]:
            try:
                samples = list(adapter.episode_samples(ep))
            except Exception as exc:  # noqa: BLE001 - that episode fails later, named
                logger.debug("probe: episode skipped: %s", exc)
                continue
            if samples:
                return samples[:n], episodes
        return [], episodes
    it = iter(episodes)
    first = next(it, None)
    if first is None:
        return [], episodes
    return list(first[1])[:n], itertools.chain([first], it)


EpisodeSource = Mapping[str, Any] | Iterable[tuple[str, Sequence[Sample]]]


def _episode_stream(adapter: InfluenceAdapter, episodes: EpisodeSource):
    if isinstance(episodes, Mapping):
        for eid, ep in episodes.items():
            yield str(eid), lambda ep=ep: adapter.episode_samples(ep)
    else:
        for eid, samples in episodes:
            yield str(eid), lambda samples=samples: list(samples)


def featurize_episodes(
    adapter: InfluenceAdapter,
    episodes: EpisodeSource,
    objective: str,
    store: FeatureStore,
    featurizer: KroneckerFeaturizer,
    cfg: FeaturizeConfig,
    only: Collection[str] | None = None,
    *,
    skipped: dict[str, str] | None = None,
    featurized: list[str] | None = None,
) -> list[str]:
    """Featurize every episode not yet in ``store``; returns all episode ids, in order.

    ``episodes`` maps episode_id -> episode (samples from ``adapter.episode_samples``) or is an
    iterable of (episode_id, samples). Batches of ``cfg.batch_size`` never cross episodes, so
    a resumed run (or another rank's shard) forms the same batches and writes identical
    features. ``only``: featurize just these ids (this rank's shard); the others are listed.
    With ``skipped``, an episode that fails (no samples, non-finite features, a bad shape) is
    recorded there with the reason and left out instead of aborting the run; ``featurized``
    collects the ids that were computed (not found in the store). Each entry is computed
    under its store lock, so a concurrent run on the same store waits and reuses it.
    """
    ids: list[str] = []
    done = cached = 0
    dtype = np.dtype(cfg.dtype)
    total = len(episodes) if isinstance(episodes, Mapping) else None
    stream = _episode_stream(adapter, episodes)
    for eid, get_samples in bar(stream, total=total, desc=f"featurize {objective}", unit="ep"):
        if only is not None and eid not in only:
            ids.append(eid)
            continue
        if store.has(eid):
            ids.append(eid)
            cached += 1
            continue
        with store.writing(eid) as present:  # another run may be writing this entry
            if present:
                ids.append(eid)
                cached += 1
                continue
            try:
                _featurize_one(adapter, eid, get_samples, objective, store, featurizer, cfg,
                               dtype)
            except (ValueError, TypeError, IndexError, KeyError, ArithmeticError,
                    RuntimeError) as exc:
                if skipped is None:
                    raise
                skipped[eid] = f"{objective} featurization failed: {type(exc).__name__}: {exc}"
                logger.warning("episode %s: %s", eid, skipped[eid])
                continue
        ids.append(eid)
        if featurized is not None:
            featurized.append(eid)
        done += 1
    logger.info("featurized %d episodes (%s), %d already in the store %s",
                done, objective, cached, store.path)
    return ids


def _featurize_one(adapter, eid, get_samples, objective, store, featurizer, cfg, dtype) -> None:
    samples = get_samples()
    if not samples:
        raise ValueError(f"episode {eid!r} has no samples")
    rows = []
    for start in range(0, len(samples), cfg.batch_size):
        chunk = samples[start : start + cfg.batch_size]
        rows.append(
            featurizer.features(adapter, chunk, objective, cfg.num_draws, cfg.seed)
            .detach().cpu().numpy().astype(dtype, copy=False)
        )
    store.put(eid, [s.sample_id for s in samples], np.concatenate(rows))
