# curator: ATHENA curation of <bag_root>/<dataset> against its labeled rollouts.
# ros2 run athena_ros curator --ros-args --params-file config/curator.yaml
curator:
  ros__parameters:
    bag_root: bags
    dataset: sim_demo
    checkpoint: bags/sim_demo_policy     # policy checkpoint directory used for influence
    method: athena                       # athena | global | random | oracle | tss | distillation
    ratio: 0.25                          # fraction of demos removed
    min_rollouts: 2                      # refuse influence curation with fewer labeled rollouts
    mapping: ""                          # topic mapping YAML of other tools' bags; "": ours
    task: ""                             # task of bags that name none in their custom_data
    influence_config: config/influence.yaml
    curate_on_start: true                # curate the default dataset once at start-up
    result_topic: /athena/retained_demos
