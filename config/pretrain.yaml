# The default pretraining recipe: the multitask base that `athena-ros pretrain` builds and
# `train --init base`, the finetuner (init: base), `loop` and `make demo` fine-tune from.
# The base is keyed by this recipe's content (and the configs it implies); a change builds a
# new base under ~/.cache/athena_ros/bases/<key> ($ATHENA_ROS_CACHE/bases), never a stale one.
name: sim_multitask
corpus:
  # every sim task, clean demos only (the benchmark pools hold the defects)
  tasks: [lift_left, lift_right, place_on_target, transfer_cube]
  episodes_per_task: 40
  # plan seed of the corpus: episode seeds 1_000_000 + 10_000 * 900 + i, which no benchmark
  # pool (seeds 0-2000 of bench quality and loop) plans, so no task instance is shared
  seed: 900
  mix: clean
vocabulary: []           # the policy's task vocabulary; [] every sim task (athena_ros.sim.tasks)
policy:
  preset: small
  obs: state             # joints + object pose, what loop and bench quality observe
train:
  steps: 6000
  batch_size: 256
  seed: 0
