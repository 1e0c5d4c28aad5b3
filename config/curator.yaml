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
    mapping: ""                          # other tools' bags: mapping name or YAML; "": ours
    task: ""                             # task of bags that name none in their custom_data
    influence_config: config/influence.yaml
    launcher: none                       # none | torchrun: influence stages as nproc ranks
    nproc: 2                             # ranks with launcher torchrun
    device: ""                           # cpu | cuda | cuda:N; "" = influence_config's runtime.device
    adapter: ""                          # your policy: package.module:factory or an entry point
                                         # of athena_ros.adapters ("" = our flow-matching policy)
    curate_on_start: true                # curate the default dataset once at start-up
    result_topic: /athena/retained_demos
    threads: 0                           # torch threads; 0: the free cores' share (1 on 2 cores)
    nice: 10                             # below the recorder and the robot (nice 0)
    max_queued: 4                        # waiting requests; more are refused "busy: N queued"
