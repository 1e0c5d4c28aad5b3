"""The layers Eq. 5 projects, each as a weight-gradient matrix ``G = sum_t delta_t x_t^T``.

Every projected layer is, to the featurizer, a matrix ``W`` (d_out, d_in) applied to input
vectors x (augmented by a constant 1 when it has a bias), so its per-sample gradient is a sum
of outer products of output errors and inputs and ``Omega = P_in ⊗ P_out`` projects it from
the factors alone (App. A.2):

* ``linear``: ``nn.Linear`` (and subclasses such as attention's ``out_proj``) and the q/k/v
  input projections of ``nn.MultiheadAttention`` (:class:`~.attention.ProjectionSlice`, rows
  of the packed ``in_proj_weight`` or the separate weights, with their third of the bias);
* ``conv``: ``nn.Conv1d`` / ``nn.Conv2d`` with ``groups == 1``; x is an unfolded patch (C_in *
  kernel entries), output positions play the role of tokens (LoGRA);
* ``embedding``: ``nn.Embedding`` (no ``scale_grad_by_freq``, whose gradient depends on the
  batch): ``W = weight^T`` (dim, num_embeddings) applied to the one-hot x of each index, so
  ``P_in^T x = P_in[index]`` (zero at ``padding_idx``, which receives no gradient).
"""

from __future__ import annotations

import fnmatch
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from .adapter import keyed_rng
from .attention import QKV, ProjectionSlice, projections, unsupported
from .config import ProjectionConfig

#: Module types the featurizer projects (convolutions with ``groups == 1`` only; attention
#: through its projections).
PROJECTABLE = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Embedding, nn.MultiheadAttention)


def kind_of(module: nn.Module) -> str | None:
    """'linear', 'conv' or 'embedding' for a layer projected as such, else None."""
    if isinstance(module, (nn.Linear, ProjectionSlice)):
        return "linear"
    if isinstance(module, (nn.Conv1d, nn.Conv2d)) and module.groups == 1:
        return "conv"
    if isinstance(module, nn.Embedding) and not module.scale_grad_by_freq:
        return "embedding"
    return None


def layer_dims(module: nn.Module) -> tuple[int, int]:
    """(d_in, d_out) of the weight-gradient matrix: a conv's d_in is C_in * kernel entries, an
    embedding's its number of embeddings."""
    kind = kind_of(module)
    if kind == "linear":
        return module.in_features, module.out_features
    if kind == "embedding":
        return module.num_embeddings, module.embedding_dim
    return module.weight[0].numel(), module.out_channels


def sources(module: nn.Module) -> list[tuple[torch.Tensor, slice | None]]:
    """The parameters a layer's weight and bias are (or are a row block of): (parameter,
    rows) pairs, rows None for the whole parameter."""
    if isinstance(module, ProjectionSlice):
        m, e, i = module._mha, module._mha.embed_dim, module.which
        rows = slice(i * e, (i + 1) * e)
        out = ([(m.in_proj_weight, rows)] if m._qkv_same_embed_dim
               else [((m.q_proj_weight, m.k_proj_weight, m.v_proj_weight)[i], None)])
        return out + ([(m.in_proj_bias, rows)] if m.in_proj_bias is not None else [])
    bias = getattr(module, "bias", None)
    return [(module.weight, None)] + ([(bias, None)] if bias is not None else [])


@dataclass(frozen=True)
class ProjectedLayer:
    """One projected layer and its seeded Gaussian factors (entries N(0, 1/k))."""

    name: str
    module: nn.Module  # nn.Linear, ProjectionSlice, nn.Conv1d, nn.Conv2d or nn.Embedding
    p_in: torch.Tensor  # (d_in + has_bias, k_in); the last row multiplies the bias input 1
    p_out: torch.Tensor  # (d_out, k_out)

    @property
    def kind(self) -> str:
        return kind_of(self.module) or ""

    @property
    def has_bias(self) -> bool:
        return getattr(self.module, "bias", None) is not None

    @property
    def feature_dim(self) -> int:
        return self.p_in.shape[1] * self.p_out.shape[1]

    @property
    def is_conv(self) -> bool:
        return self.kind == "conv"

    @property
    def num_params(self) -> int:
        """Parameters this layer's features cover (its weight and bias entries)."""
        w = self.module.weight
        return w.numel() + (self.module.bias.numel() if self.has_bias else 0)

    def project_input(self, x: torch.Tensor, batch: int) -> torch.Tensor:
        """(B, T, k_in): P_in^T [x; 1] for every token (conv: output position) of every sample."""
        d_in = self.p_in.shape[0] - self.has_bias
        if self.kind == "conv":
            # P_in^T u_p for every output position p: a convolution with k_in kernels.
            kernels = self.p_in[:d_in].T.reshape(-1, *self.module.weight.shape[1:])
            xp = self.module._conv_forward(x, kernels, None).flatten(2).transpose(1, 2)
        elif self.kind == "embedding":
            xp = self.p_in[x]  # P_in^T onehot(index)
            pad = self.module.padding_idx
            if pad is not None:
                xp = xp * (x != pad).unsqueeze(-1).to(xp.dtype)
        else:
            xp = x @ self.p_in[:d_in]
        xp = _per_sample(xp, batch, self.name, "input")
        return xp + self.p_in[d_in] if self.has_bias else xp

    def output_error(self, g: torch.Tensor, batch: int) -> torch.Tensor:
        """(B, T, d_out): the error at the layer's output, tokens (positions) on dim 1."""
        if self.kind == "conv":
            g = g.flatten(2).transpose(1, 2)
        return _per_sample(g, batch, self.name, "output error")

    def gradient_matrix(self, grads: dict[int, torch.Tensor]) -> torch.Tensor:
        """G (d_out, d_in + has_bias) from the gradients of its source parameters (by id):
        the exact counterpart whose projection ``P_out^T G P_in`` the features sum to."""
        parts = []
        for param, rows in sources(self.module):
            g = grads[id(param)]
            parts.append(g if rows is None else g[rows])
        w = parts[0]
        if self.kind == "embedding":
            w = w.T
        w = w.reshape(w.shape[0], -1)
        return torch.cat([w, parts[1][:, None]], dim=1) if self.has_bias else w


def _per_sample(t: torch.Tensor, batch: int, name: str, what: str) -> torch.Tensor:
    if t.dim() == 0 or t.shape[0] % batch:
        raise ValueError(
            f"layer {name!r}: {what} of shape {tuple(t.shape)} does not have the batch of "
            f"{batch} samples on its leading dimension (see influence.adapter contract)"
        )
    return t.reshape(batch, -1, t.shape[-1])


def _matches(name: str, cfg: ProjectionConfig) -> bool:
    return (any(fnmatch.fnmatchcase(name, p) for p in cfg.layers)
            and not any(fnmatch.fnmatchcase(name, p) for p in cfg.exclude))


def select_layers(
    model: nn.Module, cfg: ProjectionConfig, excluded: dict[str, str] | None = None,
) -> list[tuple[str, nn.Module]]:
    """The projectable layers whose names match ``cfg.layers`` and not ``cfg.exclude``.

    An attention module ``a`` contributes ``a.q_proj``, ``a.k_proj``, ``a.v_proj`` (its
    :class:`~.attention.ProjectionSlice` modules, matched by those names) and its own
    ``a.out_proj``. One whose forward cannot be swapped is left out with its ``out_proj``,
    the reason in ``excluded``."""
    chosen: list[tuple[str, nn.Module]] = []
    skip: set[int] = set()
    for name, mod in model.named_modules():
        if isinstance(mod, nn.MultiheadAttention):
            why = unsupported(mod)
            if why:
                skip.add(id(mod.out_proj))
                if excluded is not None:
                    excluded[name] = f"attention not projected: {why}"
                continue
            chosen += [(f"{name}.{q}", p) for q, p in zip(QKV, projections(mod), strict=True)
                       if _matches(f"{name}.{q}", cfg)]
        elif kind_of(mod) and id(mod) not in skip and _matches(name, cfg):
            chosen.append((name, mod))
    if not chosen:
        layers = [n for n, m in model.named_modules()
                  if kind_of(m) or isinstance(m, nn.MultiheadAttention)]
        raise ValueError(
            f"no projectable layer: patterns {cfg.layers} (exclude {cfg.exclude}) match no "
            f"nn.Linear/nn.Conv1d/nn.Conv2d/nn.Embedding/nn.MultiheadAttention projection of "
            f"{type(model).__name__}; its projectable modules are {layers or 'none'}"
        )
    return chosen


def make_projections(model: nn.Module, cfg: ProjectionConfig,
                     excluded: dict[str, str] | None = None) -> list[ProjectedLayer]:
    """Seeded (P_in, P_out) per selected layer; seeds depend on (cfg.seed, layer name) only."""
    layers = []
    for name, mod in select_layers(model, cfg, excluded):
        rng = keyed_rng(cfg.seed, name)
        d_in, d_out = layer_dims(mod)
        d_in += getattr(mod, "bias", None) is not None
        p_in = torch.from_numpy(rng.standard_normal((d_in, cfg.k_in)) / cfg.k_in**0.5)
        p_out = torch.from_numpy(rng.standard_normal((d_out, cfg.k_out)))
        p_out /= cfg.k_out**0.5
        w = mod.weight
        layers.append(ProjectedLayer(name, mod, p_in.to(device=w.device, dtype=w.dtype),
                                     p_out.to(device=w.device, dtype=w.dtype)))
    return layers


def covered_elements(layers: Sequence[ProjectedLayer]) -> dict[int, int]:
    """Parameter id -> how many of its entries the layers' features cover."""
    out: dict[int, int] = {}
    for layer in layers:
        for param, rows in sources(layer.module):
            n = param.numel() if rows is None else param[rows].numel()
            out[id(param)] = min(param.numel(), out.get(id(param), 0) + n)
    return out


def coverage(model: nn.Module, layers: Sequence[ProjectedLayer]) -> tuple[int, int]:
    """(parameters in projected layers, all trainable parameters) of ``model``."""
    done = covered_elements(layers)
    covered = sum(done.get(id(p), 0) for p in model.parameters())
    total = sum(p.numel() for p in model.parameters() if p.requires_grad or id(p) in done)
    return covered, max(total, covered)
