"""``nn.MultiheadAttention`` with its projections called as modules, for Eq. 5's Kronecker form.

Torch's attention applies its q/k/v input projections (the packed ``in_proj_weight`` or the
separate ``q_proj_weight`` / ``k_proj_weight`` / ``v_proj_weight``, with ``in_proj_bias``) and
its ``out_proj`` functionally inside ``F.multi_head_attention_forward``: no module is called,
so no hook sees the activations x and errors delta whose outer products are the weight
gradients (App. A.2). For the duration of featurization :func:`linear_attention` swaps in, per
attention module, a functionally identical forward in which each input projection is a
:class:`ProjectionSlice` module (``x -> x W_q^T + b_q`` on its slice of the packed parameters)
and ``out_proj`` is called as the ``nn.Linear`` it is. Each projection is then an ordinary
linear layer to the featurizer: ``phi^l = sum_t (P_in^T [x_t; 1]) ⊗ (P_out^T delta_t)``.

The forward follows ``F.multi_head_attention_forward`` step by step (masks canonicalized the
same way, ``bias_k`` / ``bias_v``, ``add_zero_attn``, dropout in training mode, the averaged or
per-head weights), so outputs equal torch's to float tolerance (tests/test_influence_attention).
Projections always see batch-first inputs ``(N, L, E)``, whatever ``batch_first``, so samples
are on their leading dimension as the adapter contract asks. The original forward is back on
exit, also after an error.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

QKV = ("q_proj", "k_proj", "v_proj")


class ProjectionSlice(nn.Module):
    """Input projection ``which`` (0: q, 1: k, 2: v) of an attention module, as a module.

    Its ``weight`` and ``bias`` are views of the attention's own parameters (a row block of
    ``in_proj_weight`` or the separate projection weight, a third of ``in_proj_bias``), so
    gradients reach those parameters exactly as in torch's forward. The attention module is
    held outside the module tree (no registration, no cycle)."""

    def __init__(self, mha: nn.MultiheadAttention, which: int) -> None:
        super().__init__()
        object.__setattr__(self, "_mha", mha)
        self.which = which
        e = mha.embed_dim
        self.out_features = e
        self.in_features = (e if mha._qkv_same_embed_dim
                            else (e, mha.kdim, mha.vdim)[which])

    @property
    def weight(self) -> torch.Tensor:
        m, e, i = self._mha, self._mha.embed_dim, self.which
        if m._qkv_same_embed_dim:
            return m.in_proj_weight[i * e:(i + 1) * e]
        return (m.q_proj_weight, m.k_proj_weight, m.v_proj_weight)[i]

    @property
    def bias(self) -> torch.Tensor | None:
        b, e, i = self._mha.in_proj_bias, self._mha.embed_dim, self.which
        return None if b is None else b[i * e:(i + 1) * e]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight, self.bias)


def projections(mha: nn.MultiheadAttention) -> tuple[ProjectionSlice, ...]:
    """The q, k and v :class:`ProjectionSlice` modules of ``mha``."""
    return tuple(ProjectionSlice(mha, i) for i in range(3))


def attention_forward(
    mha: nn.MultiheadAttention,
    proj: tuple[ProjectionSlice, ...],
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    key_padding_mask: torch.Tensor | None = None,
    need_weights: bool = True,
    attn_mask: torch.Tensor | None = None,
    average_attn_weights: bool = True,
    is_causal: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``mha(query, key, value, ...)`` computed with ``proj`` and ``mha.out_proj`` called as
    modules on batch-first tensors (the arguments and results of ``nn.MultiheadAttention``)."""
    batched = query.dim() == 3
    if not batched:  # unbatched (L, E): a batch of one
        query, key, value = (t.unsqueeze(0) for t in (query, key, value))
        if key_padding_mask is not None:
            key_padding_mask = key_padding_mask.unsqueeze(0)
    elif not mha.batch_first:
        query, key, value = (t.transpose(0, 1) for t in (query, key, value))
    n, tgt_len, e = query.shape
    h, hd = mha.num_heads, mha.head_dim
    key_padding_mask = F._canonical_mask(
        mask=key_padding_mask, mask_name="key_padding_mask",
        other_type=F._none_or_dtype(attn_mask), other_name="attn_mask",
        target_type=query.dtype)
    if is_causal and attn_mask is None:
        raise RuntimeError("Need attn_mask if specifying the is_causal hint. You may use the "
                           "Transformer module method `generate_square_subsequent_mask` to "
                           "create this mask.")
    attn_mask = F._canonical_mask(mask=attn_mask, mask_name="attn_mask", other_type=None,
                                  other_name="", target_type=query.dtype, check_other=False)
    q, k, v = proj[0](query), proj[1](key), proj[2](value)  # (N, L|S, E)
    if attn_mask is not None and attn_mask.dim() == 2:
        attn_mask = attn_mask.unsqueeze(0)
    if mha.bias_k is not None and mha.bias_v is not None:
        k = torch.cat([k, mha.bias_k.reshape(1, 1, e).expand(n, 1, e)], dim=1)
        v = torch.cat([v, mha.bias_v.reshape(1, 1, e).expand(n, 1, e)], dim=1)
        attn_mask = None if attn_mask is None else F.pad(attn_mask, (0, 1))
        key_padding_mask = None if key_padding_mask is None else F.pad(key_padding_mask, (0, 1))
    q = q.reshape(n, tgt_len, h, hd).transpose(1, 2).reshape(n * h, tgt_len, hd)
    k = k.reshape(n, k.shape[1], h, hd).transpose(1, 2).reshape(n * h, -1, hd)
    v = v.reshape(n, v.shape[1], h, hd).transpose(1, 2).reshape(n * h, -1, hd)
    if mha.add_zero_attn:
        k = torch.cat([k, k.new_zeros(n * h, 1, hd)], dim=1)
        v = torch.cat([v, v.new_zeros(n * h, 1, hd)], dim=1)
        attn_mask = None if attn_mask is None else F.pad(attn_mask, (0, 1))
        key_padding_mask = None if key_padding_mask is None else F.pad(key_padding_mask, (0, 1))
    src_len = k.shape[1]
    if key_padding_mask is not None:
        kpm = key_padding_mask.reshape(n, 1, 1, src_len).expand(-1, h, -1, -1)
        kpm = kpm.reshape(n * h, 1, src_len)
        attn_mask = kpm if attn_mask is None else attn_mask + kpm
    scores = torch.bmm(q * math.sqrt(1.0 / hd), k.transpose(-2, -1))
    if attn_mask is not None:
        scores = scores + attn_mask
    weights = torch.softmax(scores, dim=-1)
    if mha.training and mha.dropout > 0.0:
        weights = F.dropout(weights, p=mha.dropout)
    out = torch.bmm(weights, v).reshape(n, h, tgt_len, hd).transpose(1, 2)
    out = mha.out_proj(out.reshape(n, tgt_len, e))  # a module call: hooks see it
    if not batched:
        out = out.squeeze(0)
    elif not mha.batch_first:
        out = out.transpose(0, 1)
    if not need_weights:
        return out, None
    weights = weights.reshape(n, h, tgt_len, src_len)
    if average_attn_weights:
        weights = weights.mean(dim=1)
    return out, (weights if batched else weights.squeeze(0))


def unsupported(mha: nn.MultiheadAttention) -> str:
    """Why ``mha`` cannot be swapped ('' when it can)."""
    if type(mha).forward is not nn.MultiheadAttention.forward:
        return f"{type(mha).__name__} overrides MultiheadAttention.forward"
    if "forward" in vars(mha):
        return "its forward is patched already"
    return ""


@contextlib.contextmanager
def linear_attention(
    modules: dict[nn.MultiheadAttention, tuple[ProjectionSlice, ...]],
) -> Iterator[None]:
    """Within the block, each attention module of ``modules`` runs :func:`attention_forward`
    with its projection modules; its own forward is back on exit."""
    swapped: list[nn.MultiheadAttention] = []
    try:
        for mha, proj in modules.items():

            def forward(*args: Any, _m: nn.MultiheadAttention = mha,
                        _p: tuple[ProjectionSlice, ...] = proj, **kwargs: Any):
                return attention_forward(_m, _p, *args, **kwargs)

            mha.forward = forward  # an instance attribute shadows the class's forward
            swapped.append(mha)
        yield
    finally:
        for mha in swapped:
            del mha.forward
