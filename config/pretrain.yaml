# The default pretraining recipe: the multitask base that `athena-ros pretrain` builds and
# `train --init base`, the finetuner (init: base), `loop` and `make demo` fine-tune from.
# The base is keyed by this recipe's content (and the configs it implies); a change builds a
# new base under ~/.cache/athena_ros/bases/<key> ($ATHENA_ROS_CACHE/bases), never a stale one.
name: sim_multitask
corpus:
  # the simulator's pretraining corpus: clean, successful demos of 10 task variants that the
  # benchmark pool (config/sim_pool_multitask.yaml) does not hold, 100 each. Or inline:
  # {tasks: [...], episodes_per_task: N, seed: S, mix: clean}
  recipe: sim_pretrain.yaml
vocabulary: []           # the policy's task vocabulary; [] every sim task (athena_ros.sim.tasks)
policy:
  preset: small
  obs: state             # joints + object pose, what loop and bench quality observe
train:
  steps: 6000
  batch_size: 256
  seed: 0
