"""Files that make athena_ros a ROS 2 package once installed (ament index marker, node
entry points in ``lib/athena_ros/``) and the set-up helper that fixes the ROS wheels' cmake
exports. Installed as data files by pyproject.toml."""
