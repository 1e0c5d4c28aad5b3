"""Configuration of every influence stage: one dataclass per stage, each field self-documenting.

Fields carry ``metadata={"help": ...}`` (Kronfluence style) so a CLI or a node can print them.
``InfluenceConfig.from_yaml`` loads a YAML file over the shipped ``config/influence.yaml``
(:func:`shipped_path`): the keys a file names replace the shipped ones, the others keep the
shipped values, never the dataclass defaults, so a partial config and the shipped one cannot
disagree; ``InfluenceConfig.shipped()`` is the shipped file alone. Unknown keys are an error.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

TEST_QUANTITIES = ("square_flow", "rollout_loss")
RETURN_WEIGHTINGS = ("paper", "balanced", "success")


def _help(text: str) -> dict[str, str]:
    return {"help": text}


@dataclass
class ProjectionConfig:
    """Kronecker projection of Eq. 5: one seeded Gaussian pair (P_in, P_out) per projected layer."""

    k_in: int = field(default=32, metadata=_help("Columns of P_in (projected input activations)."))
    k_out: int = field(default=32, metadata=_help("Columns of P_out (projected output errors)."))
    layers: list[str] = field(
        default_factory=lambda: ["*"],
        metadata=_help(
            "fnmatch patterns over module names (model.named_modules()) selecting the nn.Linear, "
            "nn.Conv1d / nn.Conv2d (groups 1) and nn.Embedding layers to project, and the "
            "q/k/v input projections of an nn.MultiheadAttention 'a' as 'a.q_proj', 'a.k_proj', "
            "'a.v_proj' (its out_proj is 'a.out_proj'); '*' selects all of them."
        ),
    )
    exclude: list[str] = field(
        default_factory=list, metadata=_help("fnmatch patterns removed from the selection.")
    )
    seed: int = field(default=0, metadata=_help("Seed of the projection matrices."))
    min_coverage: float = field(
        default=0.9,
        metadata=_help(
            "Warn (log, report, /diagnostics) when the projected layers hold less than this "
            "share of the model's trainable parameters (influence.coverage); not a feature key."
        ),
    )

    def feature_dim(self, n_layers: int) -> int:
        """P = n_layers * k_in * k_out."""
        return n_layers * self.k_in * self.k_out


@dataclass
class FeaturizeConfig:
    """Per-sample gradient featurization (Eq. 5) over both objectives of App. A.1."""

    num_draws: int = field(
        default=4, metadata=_help("M: (tau, eps) Monte-Carlo draws per sample (App. A.1).")
    )
    batch_size: int = field(
        default=64, metadata=_help("Samples per backward pass (batches never cross episodes).")
    )
    seed: int = field(
        default=0,
        metadata=_help("Noise seed; a sample's draws are seeded by (seed, crc32(sample_id))."),
    )
    dtype: str = field(
        default="float32", metadata=_help("Storage dtype of features: float32 or float64.")
    )
    test_quantity: str = field(
        default="square_flow",
        metadata=_help(
            "Rollout objective: 'square_flow' (the paper's f_sf, App. A.1) or 'rollout_loss' "
            "(flow-matching loss of the rollout's executed chunks, CUPID-style)."
        ),
    )

    def __post_init__(self) -> None:
        if self.test_quantity not in TEST_QUANTITIES:
            raise ValueError(f"featurize.test_quantity must be one of {TEST_QUANTITIES}, "
                             f"got {self.test_quantity!r}")


@dataclass
class StoreConfig:
    """On-disk feature store (resumable; features streamed in row blocks)."""

    root: str = field(
        default="",
        metadata=_help(
            "Directory of the feature store; empty: <report dir>/features (curation), a relative "
            "path is taken from the report directory, never from the working directory."
        ),
    )
    block_rows: int = field(
        default=8192, metadata=_help("Rows of G per streamed block (bounds memory).")
    )
    max_gb: float | None = field(
        default=50.0,
        metadata=_help(
            "Most GB the store root holds, never exceeded (a write makes room first): least "
            "recently used keys are evicted whole; null: no cap."
        ),
    )
    min_free_mb: float | None = field(
        default=None,
        metadata=_help(
            "MB a write always leaves free on the store's disk (it evicts, else stops with a "
            "clear error); null: the recorder's min_free_mb (config/recorder.yaml)."
        ),
    )
    form: str = field(
        default="plain",
        metadata=_help(
            "On-disk form of the features: 'plain' (featurize.dtype) or 'float16' (half of "
            "float32's bytes: each entry scaled by a power of two, read back as featurize.dtype)."
        ),
    )


@dataclass
class HessianConfig:
    """Damped Gauss-Newton inverse: RTA (Eq. 6) or the dense reference (Eq. 3)."""

    method: str = field(
        default="rta", metadata=_help("'rta' (Eq. 6, randomized truncation) or 'dense' (Eq. 3).")
    )
    rank: int = field(default=128, metadata=_help("r: retained spectral components of G."))
    oversampling: int = field(
        default=16, metadata=_help("Extra random directions of the range finder (r + p).")
    )
    power_iters: int = field(
        default=1, metadata=_help("Power (subspace) iterations on G^T G, one pass over G each.")
    )
    damping: float | None = field(
        default=None,
        metadata=_help("lambda; null applies the rule damping_scale * trace(G^T G) / P."),
    )
    damping_scale: float = field(
        default=0.1,
        metadata=_help("Rule for lambda: this fraction of the mean eigenvalue of G^T G."),
    )
    complement: bool = field(
        default=False,
        metadata=_help(
            "Add the exact inverse on the complement of span(V_r): "
            "(1/lambda)(phi_te.phi_tr - phi~_te.phi~_tr)."
        ),
    )
    seed: int = field(default=0, metadata=_help("Seed of the range finder's test matrix."))
    dtype: str = field(
        default="float32",
        metadata=_help("Dtype of the streamed products G_b^T (G_b Q); small matrices use float64."),
    )


@dataclass
class MIIConfig:
    """Scores of Sec. 4.2: MII (Prop. 4.1, Alg. 1), Global (Eq. 2) or local only."""

    method: str = field(
        default="mii",
        metadata=_help("'mii' (Prop. 4.1), 'global' (Eq. 2, one ranking) or 'local' (own task)."),
    )
    epsilon: float = field(
        default=1e-3, metadata=_help("Utility floor eps in u = max(eps, 1 - rank / n).")
    )
    returns: str = field(
        default="paper",
        metadata=_help(
            "Return weighting: 'paper' (R = +-1 over all rollouts, Eq. 2), 'balanced' "
            "(mean over successes minus mean over failures) or 'success' (R = 1 / 0: mean "
            "over the successes only)."
        ),
    )

    def __post_init__(self) -> None:
        if self.returns not in RETURN_WEIGHTINGS:
            raise ValueError(f"mii.returns must be one of {RETURN_WEIGHTINGS}, "
                             f"got {self.returns!r}")


@dataclass
class CurationConfig:
    """The baselines of App. B.3 and the rollout classifier's settings. The filtering ratio is
    the request's (``--ratio``; default the method's pre-registered one), not a config key."""

    seed: int = field(default=0, metadata=_help("Seed of the Random baseline."))
    tss_gamma: float = field(default=1.0, metadata=_help("TSS gripper weight gamma (App. B.3)."))
    tss_aggregate: str = field(
        default="mean", metadata=_help("TSS frame-to-demo aggregation: 'mean' or 'sum'.")
    )
    resample_length: int = field(
        default=100, metadata=_help("Distillation: frames each demo is resampled to.")
    )
    demo_score_hidden: int = field(
        default=32, metadata=_help("Demo-SCORE: hidden width of its MLP (0: logistic regression).")
    )
    demo_score_epochs: int = field(
        default=30, metadata=_help("Demo-SCORE: most epochs; cross-validation picks how many.")
    )
    demo_score_folds: int = field(
        default=3, metadata=_help("Demo-SCORE: folds over rollouts for picking the epoch.")
    )
    demo_score_lr: float = field(default=3e-3, metadata=_help("Demo-SCORE: Adam learning rate."))
    demo_score_weight_decay: float = field(
        default=1e-3, metadata=_help("Demo-SCORE: Adam weight decay.")
    )


@dataclass
class EnsembleConfig:
    """Ensembles over checkpoints and training seeds (TracIn / TRAK style,
    ``influence.ensemble``)."""

    checkpoints: int = field(
        default=1,
        metadata=_help(
            "K: score the demos with the checkpoint and the K - 1 before it that training kept "
            "(<checkpoint>/history, `train --keep-checkpoints K`), standardize each member's "
            "scores within each task and average them; 1 = the checkpoint alone (the paper). "
            "ATHENA and Global only (CUPID-style keeps its own form)."
        ),
    )

    policies: list[str] = field(
        default_factory=list,
        metadata=_help(
            "Other policies trained on the same demos (other training seeds): checkpoint "
            "directories, absolute or relative to the working directory, whose scores join the "
            "ensemble, standardized and averaged in the same way. Across training seeds is "
            "where the scores vary most (RESULTS.md, `bench decompose`); each member costs "
            "one featurization."
        ),
    )

    def __post_init__(self) -> None:
        if self.checkpoints < 1:
            raise ValueError(f"ensemble.checkpoints must be >= 1, got {self.checkpoints}")
        if not all(isinstance(p, str) and p for p in self.policies):
            raise ValueError(f"ensemble.policies must be checkpoint paths, got {self.policies!r}")


@dataclass
class RuntimeConfig:
    """Where the stages run (the feature store stays on disk whatever the device)."""

    device: str = field(
        default="cpu",
        metadata=_help(
            "Featurizer, RTA products and S[j, i]: 'cpu', 'cuda' (under torchrun: "
            "cuda:LOCAL_RANK) or 'cuda:N'; asking for CUDA without a GPU is an error."
        ),
    )


@dataclass
class InfluenceConfig:
    """All stages together, as in ``config/influence.yaml``."""

    projection: ProjectionConfig = field(
        default_factory=ProjectionConfig, metadata=_help("Kronecker projection (Eq. 5).")
    )
    featurize: FeaturizeConfig = field(
        default_factory=FeaturizeConfig, metadata=_help("Per-sample featurization.")
    )
    store: StoreConfig = field(default_factory=StoreConfig, metadata=_help("Feature store."))
    hessian: HessianConfig = field(
        default_factory=HessianConfig, metadata=_help("Inverse-Hessian stage (Eq. 3 / 6).")
    )
    mii: MIIConfig = field(default_factory=MIIConfig, metadata=_help("Scoring (Sec. 4.2)."))
    curation: CurationConfig = field(
        default_factory=CurationConfig, metadata=_help("Selection and baselines.")
    )
    ensemble: EnsembleConfig = field(
        default_factory=EnsembleConfig, metadata=_help("Checkpoint ensembles.")
    )
    runtime: RuntimeConfig = field(
        default_factory=RuntimeConfig, metadata=_help("Device of the computation.")
    )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> InfluenceConfig:
        """Build from a nested dict; unknown sections or keys raise ``ValueError``."""
        kwargs: dict[str, Any] = {}
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for section, values in (data or {}).items():
            if section not in fields:
                raise ValueError(f"unknown config section {section!r}; known: {sorted(fields)}")
            kwargs[section] = _build(fields[section].default_factory, values or {}, section)
        return cls(**kwargs)

    @classmethod
    def from_yaml(cls, path: str | Path, overlay: bool = True) -> InfluenceConfig:
        """Load ``path`` (YAML mapping section -> field -> value) over the shipped config
        (``overlay``; without it, over the dataclass defaults)."""
        data = _read_yaml(path)
        if overlay:
            data = overlay_dicts(_read_yaml(shipped_path()), data)
        return cls.from_dict(data)

    @classmethod
    def shipped(cls) -> InfluenceConfig:
        """The shipped ``config/influence.yaml``: the defaults every partial config fills from."""
        return cls.from_dict(_read_yaml(shipped_path()))


def shipped_path() -> Path:
    """The shipped ``influence.yaml``: ``config/`` of the source tree, else the installed
    ``<prefix>/share/athena_ros/config/``; FileNotFoundError naming both."""
    here = Path(__file__).resolve().parents[2]
    candidates = [here / "config" / "influence.yaml",
                  Path(sys.prefix) / "share" / "athena_ros" / "config" / "influence.yaml"]
    for path in candidates:
        if os.path.isfile(path):
            return path
    raise FileNotFoundError(f"the shipped influence.yaml is in none of {candidates}")


def overlay_dicts(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``base`` with each section's keys replaced by ``top``'s (sections merged key by key)."""
    out = {k: dict(v or {}) for k, v in base.items()}
    for section, values in top.items():
        if isinstance(values, dict) and isinstance(out.get(section), dict):
            out[section].update(values)
        else:
            out[section] = values
    return out


def _read_yaml(path: str | Path) -> dict[str, Any]:
    with open(path, encoding="utf-8") as fh:
        data = yaml.safe_load(fh) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: an influence config is a mapping section -> key -> value")
    return data


def _build(factory: Any, values: dict[str, Any], section: str) -> Any:
    known = {f.name for f in dataclasses.fields(factory)}
    unknown = set(values) - known
    if section == "curation" and "rho" in unknown:  # read by nothing, so it went
        raise ValueError("curation.rho is no config key: the ratio is the request's "
                         "(--ratio, the node's ratio), by default the method's pre-registered "
                         "one (config/quality_rho.yaml)")
    if unknown:
        raise ValueError(f"unknown key(s) {sorted(unknown)} in config section {section!r}")
    return factory(**values)
