# labeler: rollout labels (operator and automatic) into the bags' custom_data.
# ros2 run athena_ros labeler --ros-args --params-file config/labeler.yaml
# Labels: service ~/label (athena_msgs/srv/LabelRollout, answers written/pending/rejected; what
# `athena-ros label` calls) and topic labels_topic (athena_msgs/msg/RolloutLabel, no answer).
labeler:
  ros__parameters:
    bag_root: bags
    dataset: sim_demo
    labels_topic: /athena/rollout_labels
    events_topic: /athena/episodes
    # An episode with a .recording marker that no recorder has reported recording (on
    # /diagnostics) for this long is stale: its recorder is gone. Its labels stay pending (in
    # <dataset>/.pending_labels.json) until a restarted recorder recovers it.
    stale_after_s: 3.0
