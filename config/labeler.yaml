# labeler: rollout labels (operator and automatic) into the bags' custom_data.
# ros2 run athena_ros labeler --ros-args --params-file config/labeler.yaml
labeler:
  ros__parameters:
    bag_root: bags
    dataset: sim_demo
    labels_topic: /athena/rollout_labels
    events_topic: /athena/episodes
