# Written by `athena-ros bench quality --preregister`; do not edit after an evaluation run has read it.
rho:
  athena: 0.3
  global: 0.3
  cupid: 0.1
  demo_score: 0.5
  random: 0.3
  oracle: 0.3
  tss: 0.1
  distillation: 0.2
  jerk: 0.1
  sparc: 0.3
  outlier: 0.2
  self_influence: 0.2
  athena_outlier: 0.3
chosen_on:
  seeds:
  - 100
  - 101
  - 102
  command: athena-ros bench quality --quick --seeds 100 101 102 --work build/bench/harmful_dev
    --results '' --out build/bench/harmful_dev.json --report-only --preregister config/quality_rho.yaml
  rule: argmax over rho of the mean Youden J over the seeds, ties to the higher worst
    seed, then the lower rho (athena_ros.bench.preregister)
figures:
  athena:
    mean_j: 0.1783
    worst_j: 0.1245
    seeds: 3
  global:
    mean_j: 0.3394
    worst_j: 0.3004
    seeds: 3
  cupid:
    mean_j: -0.0513
    worst_j: -0.0806
    seeds: 3
  demo_score:
    mean_j: 0.0952
    worst_j: 0.0073
    seeds: 3
  random:
    note: athena's rho (compared at the same rho)
    mean_j: 0.022
    worst_j: -0.022
    seeds: 3
  oracle:
    mean_j: -0.0366
    worst_j: -0.0513
    seeds: 3
  tss:
    mean_j: -0.1538
    worst_j: -0.1538
    seeds: 3
  distillation:
    mean_j: 0.3419
    worst_j: 0.3223
    seeds: 3
  jerk:
    mean_j: 0.2857
    worst_j: 0.2857
    seeds: 3
  sparc:
    mean_j: 0.0269
    worst_j: -0.022
    seeds: 3
  outlier:
    mean_j: 0.5714
    worst_j: 0.5714
    seeds: 3
  self_influence:
    mean_j: 0.3077
    worst_j: 0.293
    seeds: 3
  athena_outlier:
    mean_j: 0.6227
    worst_j: 0.5934
    seeds: 3
