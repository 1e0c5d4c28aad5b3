# Simulated ALOHA demonstrations (athena_ros.sim): per-task defect mix and defect strengths.
# Fractions per task sum to 1; plan_dataset rounds them to whole episodes (largest remainder).
tasks:
  lift_right:      {clean: 0.4, jitter: 0.2, hesitation: 0.1, sloppy: 0.2, mode_mix: 0.1}
  lift_left:       {clean: 0.4, jitter: 0.2, hesitation: 0.1, sloppy: 0.2, mode_mix: 0.1}
  transfer_cube:   {clean: 0.4, jitter: 0.2, hesitation: 0.1, sloppy: 0.2, mode_mix: 0.1}
  place_on_target: {clean: 0.4, jitter: 0.2, hesitation: 0.1, sloppy: 0.2, mode_mix: 0.1}

defect_params:
  jitter:
    std: 0.03            # rad, stationary std of the noise on each arm joint target
    gripper_std: 0.15    # normalized gripper units
    correlation: 0.9     # AR(1) coefficient per 20 ms step (tremor, not white noise)
  hesitation:
    pauses: [1, 3]       # number of stops (inclusive range)
    pause_steps: [10, 30]  # length of each stop in 50 Hz steps
    slowed_segments: 2   # segments moved slowly
    slow_factor: 1.6     # their duration multiplier
  sloppy:
    offset: [0.015, 0.04] # m, horizontal distance of the closing point from the grasp point
    height: [0.0, 0.03]    # m, how much too high the gripper closes
  mode_mix: {}

# Per-task updates of defect_params (the handover is more sensitive to tremor).
task_defect_params:
  transfer_cube:
    jitter: {std: 0.015}
