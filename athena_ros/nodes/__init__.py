"""Thin rclpy adapters over the core: parameters, topics and services in, core calls out.

Each module is one node executable (``ros2 run athena_ros <module>``)."""
