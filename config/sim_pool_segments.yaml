# The segment-curation study's pool (issue 37, "Measure it"): defects local in time, so a
# demo is mostly good and one stretch of it is not (athena_ros.sim.local_defects). Four tasks
# of config/sim_pool_multitask.yaml, one or two per family (so it shares no task with
# config/sim_pretrain.yaml either), 50 demos each (200); 36% of the demos carry exactly one
# local defect, the rest are clean. Every local demo records its defective frames as ground
# truth (`defect_frames` in the bag's athena.sim_ground_truth), what
# athena_ros.bench.segment_auc scores a per-frame locator against.
# Record it: `athena-ros record-sim --recipe config/sim_pool_segments.yaml --out bags/segments`.
kind: pool
seed: 0                  # episode seeds DEMO_SEED_BASE + 10_000 * seed + i (as plan_dataset)
episodes_per_task: 50
# the kinds whose stretch the study asks a curator to find (each demo recovers: the task
# still gets done; the stretch is what an imitating policy should not learn)
harmful: [pause, jitter_burst, regrasp, idle_ends]

expert_success:          # the clean expert's stated minimum (tests/test_sim_tasks_many.py)
  lift_right: 0.9
  lift_left_high: 0.9
  place_right_to_left: 0.9
  transfer_cube: 0.9

# Per task: 32 clean, 5 pause, 5 jitter_burst, 4 regrasp, 4 idle_ends (local: 18 of 50).
tasks:
  lift_right:          &mix {clean: 0.64, pause: 0.1, jitter_burst: 0.1, regrasp: 0.08, idle_ends: 0.08}
  lift_left_high:      *mix
  place_right_to_left: *mix
  transfer_cube:       *mix

defect_params:           # sim/local_defects.py's defaults, spelled out
  pause:
    steps: [25, 75]
  jitter_burst:
    phases: [approach, lift, carry]
    std: 0.04
    gripper_std: 0.1
    correlation: 0.9
  regrasp:
    miss_height: [0.045, 0.065]
  idle_ends:
    steps: [20, 45]
    ends: [start, end, both]
