# recorder: one rosbag2 (MCAP) episode bag per episode under <bag_root>/<dataset>/<episode_id>/.
# ros2 run athena_ros recorder --ros-args --params-file config/recorder.yaml
recorder:
  ros__parameters:
    bag_root: bags
    dataset: sim_demo
    # topics, their types and QoS (reliable | sensor_data), position by position
    topics: [/follower_left/joint_states, /follower_right/joint_states, /action, /sim/object_pose]
    types: [sensor_msgs/msg/JointState, sensor_msgs/msg/JointState, sensor_msgs/msg/JointState,
            geometry_msgs/msg/PoseStamped]
    qos: [reliable, reliable, reliable, reliable]
    queue_size: 2000             # messages buffered for the writer thread; beyond: dropped, counted
    stop_settle_s: 0.3           # on stop, record until the topics are quiet this long ...
    stop_timeout_s: 3.0          # ... but no longer than this
    events_topic: /athena/episodes
