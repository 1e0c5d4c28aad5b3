# The many-task benchmark pool (athena_ros.sim.recipes): 13 tasks in three families whose
# skills overlap (lift, place, transfer), 80 demos each (1040), 35% harmful in four kinds.
# `blind` remembers a point anywhere in the task's cube range (range_fraction 1.0), so its
# actions are distributed like the clean demos' and only a rollout shows it. Shares no task
# with config/sim_pretrain.yaml (tests/test_sim_tasks_many.py). Also usable as a --mix file.
# Record it: `athena-ros record-sim --recipe config/sim_pool_multitask.yaml --out bags/pool`.
kind: pool
seed: 0                  # episode seeds DEMO_SEED_BASE + 10_000 * seed + i (as plan_dataset)
episodes_per_task: 80
harmful: [jitter, sloppy, blind, drop]

# Each task's clean scripted expert succeeds at least this often (tests/test_sim_tasks_many.py
# checks 10 seeds per task; RESULTS.md has the measured rates).
expert_success:
  lift_right: 0.9
  lift_left: 0.9
  lift_right_high: 0.9
  lift_left_high: 0.9
  lift_right_centre: 0.9
  place_on_target: 0.9
  place_right_to_left: 0.9
  place_left_to_centre: 0.9
  place_left_to_right: 0.9
  transfer_cube: 0.9
  transfer_left_to_right: 0.9
  transfer_cube_low: 0.9
  transfer_left_to_right_high: 0.9

# Per task: 36 clean, 8 hesitation, 8 mode_mix (not harmful) and 8 jitter, 4 sloppy,
# 12 blind, 4 drop (harmful: 28 of 80).
tasks:
  lift_right:                  &mix {clean: 0.45, hesitation: 0.1, mode_mix: 0.1, jitter: 0.1, sloppy: 0.05, blind: 0.15, drop: 0.05}
  lift_left:                   *mix
  lift_right_high:             *mix
  lift_left_high:              *mix
  lift_right_centre:           *mix
  place_on_target:             *mix
  place_right_to_left:         *mix
  place_left_to_centre:        *mix
  place_left_to_right:         *mix
  transfer_cube:               *mix
  transfer_left_to_right:      *mix
  transfer_cube_low:           *mix
  transfer_left_to_right_high: *mix

defect_params:           # as config/sim_tasks.yaml, except blind
  jitter:
    offset: [0.08, 0.05, -0.04, 0.0, 0.04, 0.0]
    offset_scale: [0.8, 1.2]
    std: 0.02
    gripper_std: 0.1
    correlation: 0.9
  hesitation:
    pauses: [1, 3]
    pause_steps: [10, 30]
    slowed_segments: 2
    slow_factor: 1.6
  sloppy:
    offset: [0.02, 0.04]
    direction_deg: 0.0
    direction_spread_deg: 20.0
    height: [0.005, 0.025]
  mode_mix: {}
  blind:
    range_fraction: 1.0  # the remembered point: uniform over the whole cube range
  drop: {}

# Updates of defect_params for every task of a family, then per task (task_defect_params).
family_defect_params:
  transfer:
    jitter: {std: 0.01}  # the handover is more sensitive to tremor
