# curator: ATHENA curation of <bag_root>/<dataset> against its labeled rollouts.
# ros2 run athena_ros curator --ros-args --params-file config/curator.yaml
# The keys from checkpoint to export_to are the fields of athena_ros.curation.request
# (the flags of `athena-ros curate`); "" stands for none. tests/test_curation_request.py
# checks this file against them.
curator:
  ros__parameters:
    bag_root: bags
    dataset: sim_demo
    checkpoint: bags/sim_demo_policy     # policy checkpoint directory used for influence
    method: athena_outlier               # athena | global | cupid | demo_score | random | oracle | tss | distillation | jerk | sparc | outlier | self_influence | athena_outlier: curation/methods/
    ratio: -1.0                          # fraction of demos (segment: frames) removed; -1: the method's pre-registered ratio
    mapping: ""                          # other tools' bags: mapping name or YAML; "": ours
    task: ""                             # task of bags that name none in their custom_data
    adapter: ""                          # your policy: package.module:factory or an entry point
                                         # of athena_ros.adapters ("" = our flow-matching policy)
    exclude_flagged: false               # leave out demos the recorder flagged (lost /action)
    min_rollouts: 2                      # refuse influence curation with fewer labeled rollouts
    launcher: none                       # none | torchrun: the job as nproc ranks
    nproc: 2                             # ranks with launcher torchrun
    device: ""                           # cpu | cuda | cuda:N; "" = influence_config's runtime.device
    out: ""                              # report directory or FILE.json; "" = <bag_root>/<dataset>_report
    cache_dir: ""                        # feature cache; "" = store.root, else features/ in the report dir
    granularity: demo                    # demo | segment | weights: whole demos, harmful stretches, frame weights
    smooth_frames: 5                     # segment, weights: moving-average window of per-frame influence
    min_stretch: 0                       # segment: shortest stretch in frames; 0 = the policy's chunk (never less)
    merge_gap: 0                         # segment: kept gaps shorter than this between removed stretches go too
    weight_ramp: 1.0                     # weights: ramp width from weight 1 to 0 (frame-utility units)
    export: ""                           # rosbag2 | lerobot | list: export the kept episodes too ("" none)
    export_to: ""                        # the export directory; "" = <report>/export_<format>
    influence_config: config/influence.yaml  # "" = the built-in defaults
    curate_on_start: true                # curate the default dataset once at start-up
    result_topic: /athena/retained_demos
    threads: 0                           # torch threads; 0: the free cores' share (1 on 2 cores)
    nice: 10                             # below the recorder and the robot (nice 0)
    max_queued: 4                        # waiting requests; more are refused "busy: N queued"
