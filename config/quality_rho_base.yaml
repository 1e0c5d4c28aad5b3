# Written by `athena-ros bench quality --preregister`; do not edit after an evaluation run has read it.
rho:
  athena: 0.4
  global: 0.1
  cupid: 0.3
  demo_score: 0.5
  random: 0.4
  oracle: 0.3
  tss: 0.1
  distillation: 0.2
  jerk: 0.1
  sparc: 0.3
  outlier: 0.2
  self_influence: 0.4
  athena_outlier: 0.3
chosen_on:
  seeds:
  - 100
  - 101
  - 102
  command: athena-ros bench quality --quick --no-progress --seeds 100 101 102 --work
    build/bench/quality_quick_base --out build/bench/quality_quick_base.json --results
    build/bench/quality_quick_base.md --preregister config/quality_rho_base.yaml
  rule: argmax over rho of the mean Youden J over the seeds, ties to the higher worst
    seed, then the lower rho (athena_ros.bench.preregister)
figures:
  athena:
    mean_j: 0.0733
    worst_j: 0.0
    seeds: 3
  global:
    mean_j: 0.0366
    worst_j: -0.022
    seeds: 3
  cupid:
    mean_j: 0.0073
    worst_j: -0.1538
    seeds: 3
  demo_score:
    mean_j: 0.022
    worst_j: -0.0659
    seeds: 3
  random:
    note: athena's rho (compared at the same rho)
    mean_j: -0.0098
    worst_j: -0.0586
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
    mean_j: 0.2198
    worst_j: 0.1905
    seeds: 3
  athena_outlier:
    mean_j: 0.4274
    worst_j: 0.4029
    seeds: 3
