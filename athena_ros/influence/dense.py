"""Dense reference featurization, the paper's "w/o acceleration" (Eq. 4, CUPID/TRAK style).

Explicit per-sample gradients ``g_z = grad_theta l(z)`` of the projected layers' parameters
(``torch.func.vmap`` over ``torch.func.grad``), then ``phi_z = Omega^T g_z`` with the dense
``Omega_l = P_in ⊗ P_out`` of each layer. Omega is generated in row blocks (as TRAK's chunked
projector does), so D x P is never held in memory; the cost stays O(D P) per sample. Used by
the equivalence tests and by ``athena-ros bench featurize``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch.func import functional_call, grad, vmap

from .adapter import InfluenceAdapter, Sample, draw_noise, objective_fn
from .featurize import ProjectedLayer


class _Objective(torch.nn.Module):
    """Wraps an adapter objective so ``functional_call`` can swap ``model``'s parameters."""

    def __init__(self, model: torch.nn.Module, fn: Callable[..., torch.Tensor]) -> None:
        super().__init__()
        self.model = model
        self._fn = fn

    def forward(
        self, batch: dict[str, torch.Tensor], tau: torch.Tensor, eps: torch.Tensor
    ) -> torch.Tensor:
        return self._fn(batch, tau, eps)


def per_sample_grads(
    adapter: InfluenceAdapter,
    layers: Sequence[ProjectedLayer],
    samples: Sequence[Sample],
    objective: str,
    num_draws: int,
    seed: int,
    chunk_size: int | None = None,
) -> list[torch.Tensor]:
    """Per layer, (B, d_out, d_in + has_bias): per-sample gradients ``[dW | db]``.

    The noise is the same ``draw_noise`` draw the featurizer uses; the model runs in eval mode.
    """
    model = adapter.model
    wrapper = _Objective(model, objective_fn(adapter, objective))
    names = {id(p): n for n, p in model.named_parameters()}
    wanted: dict[str, torch.Tensor] = {}
    for layer in layers:
        for p in layer.module.parameters(recurse=False):
            wanted["model." + names[id(p)]] = p.detach()
    fixed = {
        "model." + n: t.detach()
        for n, t in list(model.named_parameters()) + list(model.named_buffers())
        if "model." + n not in wanted
    }
    batch = adapter.collate(samples)
    w = layers[0].module.weight
    tau, eps = draw_noise([s.sample_id for s in samples], num_draws, tuple(adapter.noise_shape),
                          seed, dtype=w.dtype, device=w.device)

    def single(params: dict[str, torch.Tensor], sample: dict[str, torch.Tensor],
               tau1: torch.Tensor, eps1: torch.Tensor) -> torch.Tensor:
        one = {k: v.unsqueeze(0) for k, v in sample.items()}
        out = functional_call(wrapper, {**fixed, **params}, (one, tau1[None], eps1[None]))
        return out[0]

    was_training = model.training
    model.eval()
    try:
        g = vmap(grad(single), in_dims=(None, 0, 0, 0), chunk_size=chunk_size)(
            wanted, batch, tau, eps
        )
    finally:
        model.train(was_training)
    out = []
    for layer in layers:
        gw = g["model." + names[id(layer.module.weight)]]
        gw = gw.reshape(*gw.shape[:2], -1)  # a conv's (C_out, C_in, *kernel) as a matrix
        if layer.has_bias:
            gb = g["model." + names[id(layer.module.bias)]]
            gw = torch.cat([gw, gb.unsqueeze(-1)], dim=-1)
        out.append(gw)
    return out


def dense_project(
    grads: Sequence[torch.Tensor],
    layers: Sequence[ProjectedLayer],
    max_block_bytes: int = 1 << 28,
) -> torch.Tensor:
    """(B, P) ``Omega^T g`` with ``Omega_l = P_in ⊗ P_out`` generated in row blocks.

    Row ``j * d_out + i`` of ``Omega_l`` (column-major vec of the (d_out, d_in) gradient) and
    column ``a * k_out + c`` hold ``P_in[j, a] * P_out[i, c]``. A block covers whole input
    rows j, at most ``max_block_bytes`` of projection at a time.
    """
    feats = []
    for g, layer in zip(grads, layers, strict=True):
        b, d_out, d_in = g.shape
        vec = g.transpose(1, 2).reshape(b, d_in * d_out)
        bytes_per_j = d_out * layer.feature_dim * layer.p_in.element_size()
        step = max(1, max_block_bytes // bytes_per_j)
        acc = torch.zeros(b, layer.feature_dim, dtype=g.dtype, device=g.device)
        for j0 in range(0, d_in, step):
            j1 = min(d_in, j0 + step)
            omega = torch.kron(layer.p_in[j0:j1], layer.p_out)
            acc += vec[:, j0 * d_out : j1 * d_out] @ omega
        feats.append(acc)
    return torch.cat(feats, dim=1)


def dense_features(
    adapter: InfluenceAdapter,
    layers: Sequence[ProjectedLayer],
    samples: Sequence[Sample],
    objective: str,
    num_draws: int,
    seed: int,
    chunk_size: int | None = None,
    max_block_bytes: int = 1 << 28,
) -> torch.Tensor:
    """(B, P) dense projected per-sample gradients, the exact counterpart of Eq. 5."""
    grads = per_sample_grads(adapter, layers, samples, objective, num_draws, seed, chunk_size)
    return dense_project(grads, layers, max_block_bytes)
