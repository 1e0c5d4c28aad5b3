"""Topic names, message types, joint names and QoS of an episode bag (README "The loop").

Every name here is a default; the nodes take each topic as a parameter.
"""

from __future__ import annotations

from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

ARM_JOINTS: tuple[str, ...] = (
    "waist",
    "shoulder",
    "elbow",
    "forearm_roll",
    "wrist_angle",
    "wrist_rotate",
    "gripper",
)
LEFT_JOINT_NAMES: tuple[str, ...] = tuple(f"left_{j}" for j in ARM_JOINTS)
RIGHT_JOINT_NAMES: tuple[str, ...] = tuple(f"right_{j}" for j in ARM_JOINTS)
#: ALOHA order of the 14-D state and action: left arm + gripper, then right arm + gripper.
JOINT_NAMES: tuple[str, ...] = LEFT_JOINT_NAMES + RIGHT_JOINT_NAMES

LEFT_JOINT_STATES = "/follower_left/joint_states"
RIGHT_JOINT_STATES = "/follower_right/joint_states"
ACTION = "/action"
OBJECT_POSE = "/sim/object_pose"
#: The simulator's cameras (``sim_robot`` publishes them with ``publish_images``).
SIM_CAMERAS: tuple[str, ...] = ("cam_high", "cam_left_wrist", "cam_right_wrist")


def camera_topic(camera: str) -> str:
    """The image topic of a camera, as the RealSense driver names it."""
    return f"/{camera}/camera/color/image_rect_raw"


SIM_CAMERA_TOPICS: tuple[str, ...] = tuple(camera_topic(c) for c in SIM_CAMERAS)
IMAGE_TYPE = "sensor_msgs/msg/Image"

JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
POSE_STAMPED_TYPE = "geometry_msgs/msg/PoseStamped"

#: Topics every episode must contain; the object pose is optional (a real robot has none).
REQUIRED_TOPICS: tuple[str, ...] = (LEFT_JOINT_STATES, RIGHT_JOINT_STATES, ACTION)

#: Frame of the object pose; the world frame of the simulated scene.
WORLD_FRAME = "world"

#: RMW_DURATION_INFINITE as rosbag2 (Jazzy) writes it into metadata.yaml.
_INFINITE = QosTime(sec=9223372036, nsec=854775807)


def reliable_qos(depth: int = 10) -> Qos:
    """QoS offered by a default rclpy publisher: reliable, volatile, keep last ``depth``."""
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=depth,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.VOLATILE,
        deadline=_INFINITE,
        lifespan=_INFINITE,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_INFINITE,
        avoid_ros_namespace_conventions=False,
    )


def sensor_data_qos(depth: int = 5) -> Qos:
    """QoS of ``rclpy.qos.qos_profile_sensor_data``: best effort, volatile, keep last ``depth``."""
    return reliable_qos(depth)._replace(reliability=QosReliability.BEST_EFFORT)


#: QoS recorded for each topic written by the convenience writers.
DEFAULT_QOS: dict[str, Qos] = {
    LEFT_JOINT_STATES: reliable_qos(),
    RIGHT_JOINT_STATES: reliable_qos(),
    ACTION: reliable_qos(),
    OBJECT_POSE: reliable_qos(),
}
