"""Attention and embeddings in Eq. 5's Kronecker form, against their exact counterparts.

* ``influence.attention``'s forward equals ``nn.MultiheadAttention``'s (packed and separate
  projections, self and cross attention, batch_first both ways, masks, weights).
* The features of its q/k/v projections and out_proj, and of ``nn.Embedding``, equal plain
  per-sample autograd gradients (torch's own attention forward, no swap) times the explicit
  projection ``Omega = P_in ⊗ P_out``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import pytest
import torch
from torch import nn

from athena_ros.influence.attention import attention_forward, linear_attention, projections
from athena_ros.influence.config import ProjectionConfig
from athena_ros.influence.featurize import KroneckerFeaturizer

E, HEADS, VOCAB, L, S = 8, 2, 11, 5, 6


@pytest.mark.parametrize(("batch_first", "packed", "need", "average", "extras"),
                         list(itertools.product([True, False], [True, False], [True, False],
                                                [True, False], [False, True])))
def test_forward_equals_torch(batch_first, packed, need, average, extras) -> None:
    torch.manual_seed(0)
    kw = {} if packed else {"kdim": 5, "vdim": 7}
    m = nn.MultiheadAttention(E, HEADS, batch_first=batch_first, add_bias_kv=extras,
                              add_zero_attn=extras, **kw).double().eval()
    n = 3

    def seq(length: int, dim: int) -> torch.Tensor:
        shape = (n, length, dim) if batch_first else (length, n, dim)
        return torch.randn(*shape, dtype=torch.float64)

    q = seq(L, E)
    k, v = seq(S, 5 if not packed else E), seq(S, 7 if not packed else E)

    def masks(src: int) -> list[dict]:
        kpm = torch.zeros(n, src, dtype=torch.bool)
        kpm[0, -2:] = True
        return [{}, {"key_padding_mask": kpm},
                {"attn_mask": torch.randn(L, src, dtype=torch.float64)},
                {"attn_mask": torch.rand(n * HEADS, L, src) > 0.8,
                 "key_padding_mask": kpm.to(torch.float64) * -1e4}]

    calls = [([q, k, v], masks(S))] + ([([q, q, q], masks(L))] if packed else [])
    for args, cases in calls:
        for mask in cases:
            if mask.get("attn_mask") is not None and mask["attn_mask"].dtype == torch.bool:
                mask = {**mask, "key_padding_mask": mask["key_padding_mask"] < 0}
            ref = m(*args, need_weights=need, average_attn_weights=average, **mask)
            out = attention_forward(m, projections(m), *args, need_weights=need,
                                    average_attn_weights=average, **mask)
            torch.testing.assert_close(out[0], ref[0], rtol=1e-10, atol=1e-12, equal_nan=True)
            if need:
                torch.testing.assert_close(out[1], ref[1], rtol=1e-10, atol=1e-12,
                                           equal_nan=True)
            else:
                assert out[1] is None and ref[1] is None


def test_unbatched_and_the_swap_is_undone() -> None:
    torch.manual_seed(1)
    m = nn.MultiheadAttention(E, HEADS).double().eval()
    x = torch.randn(L, E, dtype=torch.float64)
    ref = m(x, x, x)
    proj = projections(m)
    with linear_attention({m: proj}):
        assert "forward" in vars(m)
        out = m(x, x, x)
    assert "forward" not in vars(m)
    torch.testing.assert_close(out[0], ref[0])
    torch.testing.assert_close(out[1], ref[1])
    with pytest.raises(RuntimeError, match="boom"), linear_attention({m: proj}):
        raise RuntimeError("boom")
    assert "forward" not in vars(m)


@dataclass(frozen=True)
class TokenSample:
    sample_id: str
    tokens: torch.Tensor  # (L,) long, 0 = padding
    feats: torch.Tensor  # (L, 3)
    memory: torch.Tensor  # (S, 4)
    target: torch.Tensor  # (L, 2)


class AttnNet(nn.Module):
    """An embedding, an attention block (self or cross, packed or separate projections, either
    layout) with masks, and a head; deterministic: no noise draws."""

    def __init__(self, packed: bool, cross: bool, batch_first: bool) -> None:
        super().__init__()
        self.cross, self.batch_first = cross, batch_first
        kdim = E if packed else 5
        self.embed = nn.Embedding(VOCAB, E, padding_idx=0)
        self.inp = nn.Linear(3, E)
        self.to_k = nn.Linear(4 if cross else E, kdim)
        self.to_v = nn.Linear(4 if cross else E, E if packed else 7)
        self.attn = nn.MultiheadAttention(E, HEADS, batch_first=batch_first,
                                          **({} if packed else {"kdim": kdim, "vdim": 7}))
        self.head = nn.Linear(E, 2)

    def forward(self, tokens, feats, memory):
        x = self.embed(tokens) + self.inp(feats)
        src = memory if self.cross else x
        k, v = self.to_k(src), self.to_v(src)
        if self.cross:
            kpm, mask = None, torch.randn(L, S, generator=torch.Generator().manual_seed(0),
                                          dtype=x.dtype)
        else:
            kpm = torch.zeros(tokens.shape, dtype=x.dtype).masked_fill(tokens == 0, -torch.inf)
            mask = nn.Transformer.generate_square_subsequent_mask(L, dtype=x.dtype)
        q = x
        if not self.batch_first:
            q, k, v = (t.transpose(0, 1) for t in (q, k, v))
        out, _ = self.attn(q, k, v, key_padding_mask=kpm, attn_mask=mask, need_weights=True)
        if not self.batch_first:
            out = out.transpose(0, 1)
        return self.head(torch.tanh(out))


class DeterministicAdapter:
    noise_shape = ()

    def __init__(self, model: nn.Module) -> None:
        self.model = model

    def episode_samples(self, episode):
        return episode

    def collate(self, samples):
        return {k: torch.stack([getattr(s, k) for s in samples])
                for k in ("tokens", "feats", "memory", "target")}

    def training_loss(self, batch, tau, eps):
        assert tau.shape == (len(batch["tokens"]), 0) and eps.shape == tau.shape
        pred = self.model(batch["tokens"], batch["feats"], batch["memory"])
        return (pred - batch["target"]).abs().sum((1, 2))

    def test_quantity(self, batch, tau, eps):
        return self.model(batch["tokens"], batch["feats"], batch["memory"]).pow(2).sum((1, 2))


def make_samples(n: int, seed: int = 0) -> list[TokenSample]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        tokens = torch.randint(1, VOCAB, (L,), generator=g)
        tokens[L - 1 - i % 2:] = 0  # padding at the end of some samples
        out.append(TokenSample(f"s{i}", tokens, torch.randn(L, 3, generator=g,
                                                             dtype=torch.float64),
                               torch.randn(S, 4, generator=g, dtype=torch.float64),
                               torch.randn(L, 2, generator=g, dtype=torch.float64)))
    return out


def exact_projected(model: nn.Module, adapter, feat: KroneckerFeaturizer, sample,
                    objective: str) -> torch.Tensor:
    """Plain autograd on one sample alone through torch's own attention forward, then each
    layer's ``vec([dW | db]) @ (P_in ⊗ P_out)``; the q/k/v blocks are read off the attention's
    parameters here, independently of the featurizer."""
    model.zero_grad()
    empty = torch.zeros(1, 0, dtype=torch.float64)
    getattr(adapter, objective)(adapter.collate([sample]), empty, empty).sum().backward()
    modules = dict(model.named_modules())
    parts = []
    for layer in feat.layers:
        owner, _, leaf = layer.name.rpartition(".")
        if leaf in ("q_proj", "k_proj", "v_proj") and isinstance(modules.get(owner),
                                                                 nn.MultiheadAttention):
            a, i = modules[owner], ("q_proj", "k_proj", "v_proj").index(leaf)
            w = (a.in_proj_weight.grad[i * E:(i + 1) * E] if a._qkv_same_embed_dim
                 else getattr(a, f"{leaf}_weight").grad)
            g = torch.cat([w, a.in_proj_bias.grad[i * E:(i + 1) * E, None]], dim=1)
        elif isinstance(modules[layer.name], nn.Embedding):
            g = modules[layer.name].weight.grad.T
        else:
            m = modules[layer.name]
            g = torch.cat([m.weight.grad, m.bias.grad[:, None]], dim=1)
        parts.append(g.T.reshape(-1) @ torch.kron(layer.p_in, layer.p_out))
    return torch.cat(parts)


@pytest.mark.parametrize(("packed", "cross", "batch_first"), [
    (True, False, True), (True, False, False), (True, True, True), (True, True, False),
    (False, True, True), (False, True, False), (False, False, True), (False, False, False)])
@pytest.mark.parametrize("objective", ["training_loss", "test_quantity"])
def test_attention_and_embedding_features_are_exact(packed, cross, batch_first,
                                                    objective) -> None:
    torch.manual_seed(2)
    model = AttnNet(packed, cross, batch_first).double().eval()
    adapter = DeterministicAdapter(model)
    feat = KroneckerFeaturizer(model, ProjectionConfig(k_in=3, k_out=2, seed=4))
    names = sorted(layer.name for layer in feat.layers)
    assert names == sorted(["embed", "inp", "to_k", "to_v", "attn.q_proj", "attn.k_proj",
                            "attn.v_proj", "attn.out_proj", "head"])
    assert feat.report["share"] == 1.0 and not feat.report["not_projected"]
    assert feat.report["by_type"]["MultiheadAttention"]["projected"] == sum(
        p.numel() for p in model.attn.parameters())  # with out_proj
    samples = make_samples(4)
    assert not feat.check(adapter, samples, 1, 0)
    phi = feat.features(adapter, samples, objective, num_draws=3, seed=0)
    assert phi.shape == (4, 9 * 6)
    for k, sample in enumerate(samples):
        ref = exact_projected(model, adapter, feat, sample, objective)
        torch.testing.assert_close(phi[k], ref, rtol=1e-9, atol=1e-11)
    assert "forward" not in vars(model.attn)  # torch's own forward is back


def test_transformer_layers_are_covered_exactly() -> None:
    """nn.TransformerEncoderLayer / DecoderLayer (torch's own modules, eval mode): every
    parameter but the LayerNorms' is projected, and the features are exact."""

    class Tiny(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.queries = nn.Parameter(torch.randn(3, E))  # a raw parameter at the root
            self.enc = nn.TransformerEncoderLayer(E, HEADS, 16, dropout=0.0, batch_first=True)
            self.dec = nn.TransformerDecoderLayer(E, HEADS, 16, dropout=0.0, batch_first=True)
            self.inp = nn.Linear(3, E)
            self.head = nn.Linear(E, 2)

        def forward(self, feats):
            mem = self.enc(self.inp(feats))
            q = self.queries.expand(feats.shape[0], -1, -1)
            return self.head(self.dec(q, mem))

    class Adapter(DeterministicAdapter):
        def training_loss(self, batch, tau, eps):
            return (self.model(batch["feats"]) - batch["target"][:, :3]).abs().sum((1, 2))

        def test_quantity(self, batch, tau, eps):
            return self.model(batch["feats"]).pow(2).sum((1, 2))

    torch.manual_seed(5)
    model = Tiny().double().eval()
    adapter = Adapter(model)
    feat = KroneckerFeaturizer(model, ProjectionConfig(k_in=2, k_out=2))
    samples = make_samples(3, seed=1)
    assert not feat.check(adapter, samples, 1, 0)
    report = feat.report
    assert report["by_type"]["MultiheadAttention"]["projected"] == \
        report["by_type"]["MultiheadAttention"]["total"] > 0
    assert report["by_type"]["LayerNorm"]["projected"] == 0
    assert "queries" in report["not_projected"] and "" not in report["not_projected"]
    assert all(n.startswith(("enc.norm", "dec.norm", "queries"))
               for n in report["not_projected"])
    phi = feat.features(adapter, samples, "training_loss", 1, 0)
    for k, sample in enumerate(samples):
        model.zero_grad()
        adapter.training_loss(adapter.collate([sample]), None, None).sum().backward()
        parts = []
        for layer in feat.layers:
            grads = {id(p): p.grad for p in model.parameters() if p.grad is not None}
            g = layer.gradient_matrix({**{id(p): torch.zeros_like(p)
                                          for p in model.parameters()}, **grads})
            parts.append(g.T.reshape(-1) @ torch.kron(layer.p_in, layer.p_out))
        torch.testing.assert_close(phi[k], torch.cat(parts), rtol=1e-9, atol=1e-11)
