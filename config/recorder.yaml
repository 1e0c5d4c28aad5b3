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
    # never dropped for lack of queue space (joint states, /action); others are beyond max_queue_mb
    control_topics: [/follower_left/joint_states, /follower_right/joint_states, /action]
    max_queue_mb: 512.0          # bytes waiting for the writer thread; beyond: non-control dropped
    flush_s: 0.2                 # end the open MCAP chunk this often (what a crash can lose)
    min_free_mb: 1024.0          # start_episode refuses with less free space under bag_root
    # A message belongs to the episode when it was published between the start and stop
    # requests; stop_episode waits for those still in flight (a publisher behind a slow
    # transport can be seconds late) until every topic has sent a message from after the stop,
    # or the latency it showed (its p99 or its last message's, x1.5 + 0.2 s) has passed since
    # the stop and it has been quiet stop_settle_s; at most stop_timeout_s. What had not come
    # by then is counted lost from the stamps' cadence, and the episode is flagged.
    stop_settle_s: 0.3
    stop_timeout_s: 10.0
    # A camera that lost more than this in one stretch (from its header stamps) is a WARN on
    # /diagnostics during the episode and flags it (athena.max_gap_s.<topic>, athena.warnings)
    max_camera_gap_s: 0.5
    # A control topic whose latency (publication to reception) p99 passes this, or any loss,
    # is a WARN on /diagnostics and flags the episode (athena.warnings), as does a topic
    # silent before the stop (longer than 1 s and 5 of its periods)
    latency_warn_ms: 50.0
    nice: 0                      # e.g. -5 to stay ahead of other work (needs CAP_SYS_NICE)
    events_topic: /athena/episodes
