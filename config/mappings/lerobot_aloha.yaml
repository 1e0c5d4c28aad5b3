# LeRobot datasets of ALOHA (lerobot/aloha_* and datasets recorded or converted the same way)
# -> athena_ros (athena_ros.episodes.readers.lerobot.read). Use:
#   athena-ros curate --bags DATASET_ROOT --mapping lerobot_aloha ...
# In a LeRobot dataset a "topic" is a column and the joints are the names info.json gives its
# entries (features.<column>.names). LeRobot's ALOHA columns are already in ALOHA order with
# the grippers normalized 0 closed .. 1 open (converted from ACT's HDF5 episodes), so nothing is
# normalized here; ranges mark the grippers' calibrated [0, 1].
name: lerobot_aloha
state:
  - topic: observation.state
    joints: [left_waist, left_shoulder, left_elbow, left_forearm_roll, left_wrist_angle,
             left_wrist_rotate, left_gripper, right_waist, right_shoulder, right_elbow,
             right_forearm_roll, right_wrist_angle, right_wrist_rotate, right_gripper]
    ranges: {left_gripper: [0.0, 1.0], right_gripper: [0.0, 1.0]}
action:
  - topic: action
    joints: [left_waist, left_shoulder, left_elbow, left_forearm_roll, left_wrist_angle,
             left_wrist_rotate, left_gripper, right_waist, right_shoulder, right_elbow,
             right_forearm_roll, right_wrist_angle, right_wrist_rotate, right_gripper]
    ranges: {left_gripper: [0.0, 1.0], right_gripper: [0.0, 1.0]}
object_pose: null
# Camera keys; a camera is named by its key without "observation.images." (cam_high ...).
cameras:
  - observation.images.cam_high
  - observation.images.cam_low
  - observation.images.cam_left_wrist
  - observation.images.cam_right_wrist
  - observation.images.top
