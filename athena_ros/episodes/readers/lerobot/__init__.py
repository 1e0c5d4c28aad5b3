"""The LeRobot dataset format, read and written in one place (as rosbag2 has one plug-in
owning both): :mod:`.meta` (layouts, paths, the version written), :mod:`.read` (episodes of
v2.0, v2.1 and v3.0 datasets) and :mod:`.write` (a v3.0 dataset as LeRobot reads it)."""
