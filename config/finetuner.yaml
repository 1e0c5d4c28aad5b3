# finetuner: trains on the retained demos of each CurationResult.
# ros2 run athena_ros finetuner --ros-args --params-file config/finetuner.yaml
finetuner:
  ros__parameters:
    bag_root: bags
    checkpoint_root: bags/checkpoints
    init: scratch                        # scratch | warm_start (from base_checkpoint)
    base_checkpoint: ""
    preset: small                        # policy size when training from scratch
    steps: 6000
    batch_size: 256
    seed: 0
    threads: 0                           # torch threads; 0: the free cores' share (1 on 2 cores)
    nice: 10                             # below the recorder and the robot (nice 0)
    mapping: ""                          # other tools' bags: mapping name or YAML; "": ours
    task: ""                             # task of bags that name none in their custom_data
    obs: ""                              # proprio | state | images (+); "": base_checkpoint's
    image_size: 24x32                    # HxW of camera images with obs images
    result_topic: /athena/retained_demos
    update_topic: /athena/policy_updates
