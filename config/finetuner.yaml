# finetuner: trains on the retained demos of each CurationResult.
# ros2 run athena_ros finetuner --ros-args --params-file config/finetuner.yaml
# The training keys are the fields of athena_ros.policy.request.TrainRequest (as
# `athena-ros train`'s flags); the tests check this file against them.
finetuner:
  ros__parameters:
    bag_root: bags
    checkpoint_root: bags/checkpoints
    # scratch | base (the default recipe's base, config/pretrain.yaml, built first when not
    # cached) | a base key | a recipe YAML | a checkpoint directory | warm_start (continue
    # base_checkpoint with its optimizer state)
    init: scratch
    base_checkpoint: ""                  # the checkpoint init warm_start continues
    cache_dir: ""                        # where bases are cached; "": ~/.cache/athena_ros/bases
    preset: small                        # policy size when training from scratch
    steps: 6000
    batch_size: 256
    seed: 0
    threads: 0                           # torch threads; 0: the free cores' share (1 on 2 cores)
    nice: 10                             # below the recorder and the robot (nice 0)
    mapping: ""                          # other tools' bags: mapping name or YAML; "": ours
    task: ""                             # task of bags that name none in their custom_data
    obs: ""                              # proprio | state | images (+); "": the start's, else state
    image_size: 24x32                    # HxW of camera images with obs images
    # your own trainer instead of ours: a command ({retained}: the retained list's JSON,
    # {out}: the checkpoint to write, {dataset}: the dataset directory) or module:function
    trainer: ""
    # where the curator's result files are (a report directory, or one result JSON): a segment
    # or weights result there that is the one handed trains on its kept stretches and weights;
    # "": the curator's default, <bag_root>/<dataset>_report
    curation_report: ""
    result_topic: /athena/retained_demos
    update_topic: /athena/policy_updates
