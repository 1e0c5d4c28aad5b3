cmake_minimum_required(VERSION 3.16)
project(athena_msgs C CXX)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/RolloutLabel.msg"
  "msg/EpisodeEvent.msg"
  "msg/DemoScore.msg"
  "msg/TaskCount.msg"
  "msg/CurationResult.msg"
  "msg/PolicyUpdate.msg"
  "msg/SimStatus.msg"
  "srv/StartEpisode.srv"
  "srv/StopEpisode.srv"
  "srv/DiscardEpisode.srv"
  "srv/Curate.srv"
  "srv/ResetSim.srv"
  "srv/LabelRollout.srv"
  "srv/CancelCuration.srv"
  DEPENDENCIES builtin_interfaces std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
