# ATHENA influence engine: every stage's configuration (athena_ros.influence.config).
# Load with InfluenceConfig.from_yaml("config/influence.yaml"); each key is documented in the
# dataclass field's help text.
projection:          # Kronecker projection, Eq. 5
  k_in: 32           # columns of P_in per layer
  k_out: 32          # columns of P_out per layer; P = layers * k_in * k_out
  layers: ["*"]      # fnmatch patterns over module names: nn.Linear, Conv1d/2d, Embedding and
                     # attention's q/k/v (`<attn>.q_proj` ...) and out_proj
  exclude: []
  seed: 0
  min_coverage: 0.9  # warn when projected layers hold less of the parameters (log, report)
featurize:
  num_draws: 4       # M (tau, eps) draws per sample, App. A.1
  batch_size: 64     # samples per backward pass (never crossing episodes)
  seed: 0            # per-sample noise from (seed, crc32(sample_id))
  dtype: float32     # storage dtype of features
  test_quantity: rollout_loss  # rollout objective: square_flow (the paper, App. A.1) or
                               # rollout_loss (flow-matching loss of the executed chunks);
                               # rollout_loss chosen with returns: success on dev seeds
                               # 100 / 101 (RESULTS.md, issue 12)
store:
  root: ""           # feature cache; "" -> <bags>_report/features (or beside --out)
  block_rows: 8192   # rows of G per streamed block
  max_gb: 50         # cap of the store root; least recently used keys are evicted whole
  min_free_mb: null  # kept free on its disk; null: the recorder's min_free_mb (recorder.yaml)
  form: float16      # float16 (half the bytes, same ranking: RESULTS.md, bench store) or plain
hessian:
  method: rta        # rta (Eq. 6) or dense (Eq. 3)
  rank: 128          # r
  oversampling: 16   # p
  power_iters: 1     # q
  damping: null      # null -> damping_scale * trace(G^T G) / P
  damping_scale: 0.1
  complement: false  # add (1/lambda)(phi_te.phi_tr - phi~_te.phi~_tr)
  seed: 0
  dtype: float32
mii:
  method: mii        # mii (Prop. 4.1), global (Eq. 2) or local
  epsilon: 0.001     # utility floor
  returns: success   # paper (R = +-1 over all rollouts, Eq. 2), balanced (mean over
                     # successes minus mean over failures) or success (R = 1 / 0: mean over
                     # the successes). success + rollout_loss chosen on dev seeds 100 / 101:
                     # jitter AUC 0.95 / 0.44 (mean 0.70) vs paper 0.29 / 0.46; seed-fragile
                     # (RESULTS.md, "Choosing the return weighting")
curation:            # the ratio is the request's (--ratio), not a config key
  seed: 0            # Random baseline
  tss_gamma: 1.0
  tss_aggregate: mean
  resample_length: 100
  demo_score_hidden: 32      # Demo-SCORE classifier: MLP width (0: logistic regression)
  demo_score_epochs: 30      # most epochs; k-fold cross-validation over rollouts picks how many
  demo_score_folds: 3
  demo_score_lr: 0.003
  demo_score_weight_decay: 0.001
ensemble:
  checkpoints: 1     # K: average the within-task standardized scores of the checkpoint and the
                     # K - 1 before it kept by `train --keep-checkpoints K` (TracIn / TRAK
                     # style); 1 = the checkpoint alone (the paper)
  policies: []       # other policies trained on the same demos with other seeds (checkpoint
                     # directories) whose standardized scores join the average; the scores
                     # vary most across training seeds (RESULTS.md, bench decompose)
runtime:
  device: cpu        # cpu | cuda | cuda:N (featurizer, RTA products, S[j, i])
