# Simulated ALOHA demonstrations (athena_ros.sim): per-task defect mix and defect strengths.
# Fractions per task sum to 1; plan_dataset rounds them to whole episodes (largest remainder).
# Harmful defects (jitter: wrong labels, sloppy: failed grasps taught) are 30% of the mix. The
# earlier mix (25% jitter, 25% sloppy) left a full-data policy no success for curation to
# learn from (1.5%, RESULTS.md); 10% jitter still costs most of the success (RESULTS.md).
tasks:
  lift_right:      {clean: 0.5, jitter: 0.1, hesitation: 0.1, sloppy: 0.2, mode_mix: 0.1}
  lift_left:       {clean: 0.5, jitter: 0.1, hesitation: 0.1, sloppy: 0.2, mode_mix: 0.1}
  transfer_cube:   {clean: 0.5, jitter: 0.1, hesitation: 0.1, sloppy: 0.2, mode_mix: 0.1}
  place_on_target: {clean: 0.5, jitter: 0.1, hesitation: 0.1, sloppy: 0.2, mode_mix: 0.1}

defect_params:
  jitter:                # a miscalibrated, noisy leader arm: labels only, the follower is clean
    offset: [0.08, 0.05, -0.04, 0.0, 0.04, 0.0]  # rad per arm joint (waist .. wrist_rotate)
    offset_scale: [0.8, 1.2]  # per-episode scale of the station's offset
    std: 0.02            # rad, stationary std of the label noise on each arm joint
    gripper_std: 0.1     # normalized gripper units
    correlation: 0.9     # AR(1) coefficient per 20 ms step (tremor, not white noise)
  hesitation:
    pauses: [1, 3]       # number of stops (inclusive range)
    pause_steps: [10, 30]  # length of each stop in 50 Hz steps
    slowed_segments: 2   # segments moved slowly
    slow_factor: 1.6     # their duration multiplier
  sloppy:
    offset: [0.02, 0.04]  # m, horizontal distance of the closing point from the grasp point
    direction_deg: 0.0    # the operator's consistent error direction (0: world +x)
    direction_spread_deg: 20.0  # per-episode spread around it
    height: [0.005, 0.025]  # m, how much too high the gripper closes
  mode_mix: {}
  blind:                 # moves to where the cube usually is (centre of the task's range)
    spread: 0.01         # m, per-episode uniform spread of the memorized point in x and y
  drop: {}               # the holding gripper opens during the motion after the grasp

# Per-task updates of defect_params.
task_defect_params:
  transfer_cube:
    jitter: {std: 0.01}  # the handover is more sensitive to tremor
