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
the role of tokens.
"""

from __future__ import annotations

import fnmatch
import logging
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from athena_ros.progress import bar

from .adapter import InfluenceAdapter, Sample, draw_noise, keyed_rng, objective_fn
from .config import FeaturizeConfig, ProjectionConfig
from .store import FeatureStore

logger = logging.getLogger(__name__)


#: Layer types the featurizer projects (convolutions with ``groups == 1`` only).
PROJECTABLE = (torch.nn.Linear, torch.nn.Conv1d, torch.nn.Conv2d)


def _projectable(module: torch.nn.Module) -> bool:
    if isinstance(module, torch.nn.Linear):
        return True
    return isinstance(module, PROJECTABLE) and module.groups == 1


def layer_dims(module: torch.nn.Module) -> tuple[int, int]:
    """(d_in, d_out) of the weight-gradient matrix: a conv's d_in is C_in * kernel entries."""
    if isinstance(module, torch.nn.Linear):
        return module.in_features, module.out_features
    return module.weight[0].numel(), module.out_channels


@dataclass(frozen=True)
class ProjectedLayer:
    """One projected layer and its seeded Gaussian factors (entries N(0, 1/k))."""

    name: str
    module: torch.nn.Module  # nn.Linear, nn.Conv1d or nn.Conv2d
    p_in: torch.Tensor  # (d_in + has_bias, k_in); the last row multiplies the bias input 1
    p_out: torch.Tensor  # (d_out, k_out)

    @property
    def has_bias(self) -> bool:
        return self.module.bias is not None

    @property
    def feature_dim(self) -> int:
        return self.p_in.shape[1] * self.p_out.shape[1]

    @property
    def is_conv(self) -> bool:
        return not isinstance(self.module, torch.nn.Linear)

    def project_input(self, x: torch.Tensor, batch: int) -> torch.Tensor:
        """(B, T, k_in): P_in^T [x; 1] for every token (conv: output position) of every sample."""
        d_in = self.p_in.shape[0] - self.has_bias
        if self.is_conv:
            # P_in^T u_p for every output position p: a convolution with k_in kernels.
            kernels = self.p_in[:d_in].T.reshape(-1, *self.module.weight.shape[1:])
            xp = self.module._conv_forward(x, kernels, None).flatten(2).transpose(1, 2)
        else:
            xp = x @ self.p_in[:d_in]
        xp = _per_sample(xp, batch, self.name, "input")
        return xp + self.p_in[d_in] if self.has_bias else xp

    def output_error(self, g: torch.Tensor, batch: int) -> torch.Tensor:
        """(B, T, d_out): the error at the layer's output, tokens (positions) on dim 1."""
        if self.is_conv:
            g = g.flatten(2).transpose(1, 2)
        return _per_sample(g, batch, self.name, "output error")


def _per_sample(t: torch.Tensor, batch: int, name: str, what: str) -> torch.Tensor:
    if t.dim() == 0 or t.shape[0] % batch:
        raise ValueError(
            f"layer {name!r}: {what} of shape {tuple(t.shape)} does not have the batch of "
            f"{batch} samples on its leading dimension (see influence.adapter contract)"
        )
    return t.reshape(batch, -1, t.shape[-1])


def select_layers(
    model: torch.nn.Module, cfg: ProjectionConfig
) -> list[tuple[str, torch.nn.Module]]:
    """The ``nn.Linear`` / ``nn.Conv1d`` / ``nn.Conv2d`` (groups 1) modules whose names match
    ``cfg.layers`` and not ``cfg.exclude``."""
    chosen = [
        (name, mod)
        for name, mod in model.named_modules()
        if _projectable(mod)
        and any(fnmatch.fnmatchcase(name, p) for p in cfg.layers)
        and not any(fnmatch.fnmatchcase(name, p) for p in cfg.exclude)
    ]
    if not chosen:
        layers = [n for n, m in model.named_modules() if _projectable(m)]
        raise ValueError(
            f"no projectable layer: patterns {cfg.layers} (exclude {cfg.exclude}) match no "
            f"nn.Linear/nn.Conv1d/nn.Conv2d of {type(model).__name__}; its projectable modules "
            f"are {layers or 'none'}"
        )
    return chosen


def make_projections(model: torch.nn.Module, cfg: ProjectionConfig) -> list[ProjectedLayer]:
    """Seeded (P_in, P_out) per selected layer; seeds depend on (cfg.seed, layer name) only."""
    layers = []
    for name, mod in select_layers(model, cfg):
        rng = keyed_rng(cfg.seed, name)
        d_in, d_out = layer_dims(mod)
        d_in += mod.bias is not None
        p_in = torch.from_numpy(rng.standard_normal((d_in, cfg.k_in)) / cfg.k_in**0.5)
        p_out = torch.from_numpy(rng.standard_normal((d_out, cfg.k_out)))
        p_out /= cfg.k_out**0.5
        w = mod.weight
        layers.append(
            ProjectedLayer(
                name,
                mod,
                p_in.to(device=w.device, dtype=w.dtype),
                p_out.to(device=w.device, dtype=w.dtype),
            )
        )
    return layers


def coverage(model: torch.nn.Module, layers: Sequence[ProjectedLayer]) -> tuple[int, int]:
    """(parameters in projected layers, all trainable parameters) of ``model``."""
    covered = sum(p.numel() for layer in layers for p in layer.module.parameters(recurse=False))
    total = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return covered, max(total, covered)


class KroneckerFeaturizer:
    """Per-sample projected gradients phi (Eq. 5) of an adapter's objectives."""

    def __init__(self, model: torch.nn.Module, cfg: ProjectionConfig) -> None:
        self.model = model
        self.cfg = cfg
        self.layers = make_projections(model, cfg)
        self.feature_dim = sum(layer.feature_dim for layer in self.layers)
        covered, total = coverage(model, self.layers)
        uncovered = [
            n
            for n, m in model.named_modules()
            if any(p.requires_grad for p in m.parameters(recurse=False))
            and all(m is not layer.module for layer in self.layers)
        ]
        logger.info(
            "projecting %d layers, P=%d; projected layers hold %d of %d parameters (%.2f%%)%s",
            len(self.layers),
            self.feature_dim,
            covered,
            total,
            100.0 * covered / total,
            f"; not projected: {', '.join(uncovered)}" if uncovered else "",
        )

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
        of any split of the draws into equal parts."""
        fn = objective_fn(adapter, objective)
        w = self.layers[0].module.weight
        batch = {k: v.to(w.device) for k, v in adapter.collate(samples).items()}
        tau, eps = noise if noise is not None else draw_noise(
            [s.sample_id for s in samples], num_draws, tuple(adapter.noise_shape), seed,
            dtype=w.dtype, device=w.device,
        )
        b = len(samples)
        records: list[list[tuple[torch.Tensor, torch.Tensor]]] = [[] for _ in self.layers]

        def hook(idx: int):
            def fwd(module: torch.nn.Module, inputs: tuple[Any, ...], output: torch.Tensor):
                xp = self.layers[idx].project_input(inputs[0].detach(), b)
                records[idx].append((xp, output))

            return fwd

        was_training = self.model.training
        frozen = [p for layer in self.layers for p in layer.module.parameters(recurse=False)
                  if not p.requires_grad]
        handles = [
            layer.module.register_forward_hook(hook(i)) for i, layer in enumerate(self.layers)
        ]
        try:
            self.model.eval()
            for p in frozen:
                p.requires_grad_(True)
            with torch.enable_grad():
                values = fn(batch, tau, eps)
                if values.shape != (b,):
                    raise ValueError(
                        f"{objective} returned shape {tuple(values.shape)}; expected ({b},)"
                    )
                silent = [self.layers[i].name for i, r in enumerate(records) if not r]
                if silent:
                    raise ValueError(
                        f"projected layer(s) {silent} were not called as modules during "
                        f"{objective} (e.g. weights used functionally); exclude them"
                    )
                outputs = [out for rec in records for _, out in rec]
                grads = torch.autograd.grad(values.sum(), outputs, allow_unused=True)
        finally:
            for h in handles:
                h.remove()
            for p in frozen:
                p.requires_grad_(False)
            self.model.train(was_training)
        feats = []
        it = iter(grads)
        for layer, rec in zip(self.layers, records, strict=True):
            acc = torch.zeros(b, layer.p_in.shape[1], layer.p_out.shape[1], dtype=w.dtype,
                              device=w.device)
            for xp, _ in rec:
                g = next(it)
                if g is not None:
                    dp = layer.output_error(g, b) @ layer.p_out
                    acc += torch.einsum("bti,bto->bio", xp, dp)
            feats.append(acc.reshape(b, -1))
        out = torch.cat(feats, dim=1)
        if not torch.isfinite(out).all():
            bad = [s.sample_id for s, ok in zip(samples, torch.isfinite(out).all(1), strict=True)
                   if not ok]
            raise FloatingPointError(f"non-finite {objective} features for samples {bad[:5]}")
        return out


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
