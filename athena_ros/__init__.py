"""athena_ros: ATHENA influence-based curation of robot demonstrations, on ROS 2 Jazzy.

The core (influence, curation, policy, sim, episodes) never imports rclpy; the ROS nodes in
:mod:`athena_ros.nodes` are thin adapters over it.
"""

__version__ = "0.1.0"
