# policy_runner: closed-loop rollouts with the newest checkpoint, recorded and auto-labeled.
# ros2 run athena_ros policy_runner --ros-args --params-file config/policy_runner.yaml
policy_runner:
  ros__parameters:
    checkpoint: bags/sim_demo_policy
    tasks: [lift_right, lift_left]
    rollouts_per_task: 5
    seed: 500                            # rollout k of a task starts from seed + k
    max_steps: 0                         # 0: the task's step budget
    state_timeout_s: 5.0
    camera_topics:                       # cameras a vision policy may observe (by first segment)
      - /cam_high/camera/color/image_rect_raw
      - /cam_low/camera/color/image_rect_raw
      - /cam_left_wrist/camera/color/image_rect_raw
      - /cam_right_wrist/camera/color/image_rect_raw
    run_on_start: false                  # else wait for ~/run_rollouts
    clock: lockstep                      # realtime: one action per wall-clock tick, chunks
                                         # sampled on another thread (sim_robot clock: realtime)
    control_hz: 50.0                     # realtime: the robot's control rate
    lead_ticks: 4                        # realtime: sample the next chunk this many ticks early
    threads: 1                           # torch threads
    labels_topic: /athena/rollout_labels
    update_topic: /athena/policy_updates
