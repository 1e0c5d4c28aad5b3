# Bags recorded by the Interbotix ALOHA ROS 2 stack -> athena_ros (athena_ros.episodes.mapping).
# Use: athena-ros curate --bags DIR --mapping interbotix_aloha --task TASK  (installed with the
# package in share/athena_ros/config/mappings/; found by name from any directory)
#
# State: the follower arms' joint states (xs_sdk names, no left_/right_ prefix). The gripper
# column is the follower's left_finger position in metres, normalized 0 closed .. 1 open with
# ACT's PUPPET_GRIPPER_POSITION_CLOSE/OPEN.
# Action: what the operator commanded, the leader arms' joint states. The gripper column is the
# leader's gripper joint angle, normalized with ACT's MASTER_GRIPPER_JOINT_CLOSE/OPEN.
# Joints are matched by name, so the order inside each message does not matter.
name: interbotix_aloha
state:
  - topic: /follower_left/joint_states
    joints: [waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate, left_finger]
    normalize: {left_finger: [0.01844, 0.05800]}
  - topic: /follower_right/joint_states
    joints: [waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate, left_finger]
    normalize: {left_finger: [0.01844, 0.05800]}
action:
  - topic: /leader_left/joint_states
    joints: [waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate, gripper]
    normalize: {gripper: [-1.65, -0.8]}
  - topic: /leader_right/joint_states
    joints: [waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate, gripper]
    normalize: {gripper: [-1.65, -0.8]}
object_pose: null   # a real robot has no object pose topic
cameras:
  - /cam_high/camera/color/image_rect_raw
  - /cam_low/camera/color/image_rect_raw
  - /cam_left_wrist/camera/color/image_rect_raw
  - /cam_right_wrist/camera/color/image_rect_raw
