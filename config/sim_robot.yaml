# sim_robot: the MuJoCo ALOHA behind the robot's topics.
# ros2 run athena_ros sim_robot --ros-args --params-file config/sim_robot.yaml
sim_robot:
  ros__parameters:
    task: transfer_cube          # task after start-up (reset by ~/reset)
    seed: 0                      # seed of the first reset
    control_hz: 50.0             # control rate; each /action advances one 1/control_hz step
    real_time_factor: 1.0        # scripted teleop publishes at control_hz * this
    publish_images: false        # render cam_high, cam_left_wrist, cam_right_wrist (EGL)
    clock: lockstep              # lockstep: one /action = one step | realtime: free-run at
                                 # control_hz on the wall clock, the latest action held
    camera_hz: 30.0              # realtime: camera rate (lockstep: every step)
    image_height: 240            # ALOHA's cameras: 480 x 640
    image_width: 320
    teleop_subscribers: 2        # scripted teleop starts once /action has this many subscribers
    teleop_wait_s: 5.0           # ... or this long after the reset
    left_joint_states: /follower_left/joint_states
    right_joint_states: /follower_right/joint_states
    action_topic: /action
    object_pose_topic: /sim/object_pose
