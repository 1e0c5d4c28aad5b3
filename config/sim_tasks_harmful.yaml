# A defect mix with three harmful kinds, 35% of the demos (athena_ros.sim; the default mix is
# config/sim_tasks.yaml): jitter (wrong labels: visible to smoothness and outlier scores),
# drop (the gripper opens too early: visible in the gripper actions) and blind (motions to
# where the cube usually is: smooth, plausible, normal length; only rollouts can show it).
# Run the benchmark on it with `--mix config/sim_tasks_harmful.yaml --harmful jitter blind drop`.
tasks:
  lift_right:      {clean: 0.45, jitter: 0.1, hesitation: 0.1, mode_mix: 0.1, blind: 0.15, drop: 0.1}
  lift_left:       {clean: 0.45, jitter: 0.1, hesitation: 0.1, mode_mix: 0.1, blind: 0.15, drop: 0.1}
  transfer_cube:   {clean: 0.45, jitter: 0.1, hesitation: 0.1, mode_mix: 0.1, blind: 0.15, drop: 0.1}
  place_on_target: {clean: 0.45, jitter: 0.1, hesitation: 0.1, mode_mix: 0.1, blind: 0.15, drop: 0.1}

defect_params:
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
  mode_mix: {}
  blind:
    spread: 0.01
  drop: {}

task_defect_params:
  transfer_cube:
    jitter: {std: 0.01}
