"""Write ALOHA demos the way the Interbotix ROS 2 stack lays them out, with rosbags only.

Independent of athena_ros on purpose (a bag from "another tool"): follower and leader joint
states under their xs_sdk names, raw gripper units, no athena custom_data, no simulator
topics. Every other episode lists the joints in another order, as a second recording setup
might. With ``--cameras HxW`` the four RealSense topics of the Interbotix stack carry
``sensor_msgs/Image`` frames (rgb8, cam_low bgr8) at 30 Hz on their own clock, starting a
little after the joint states: a bright square whose place follows the left waist.

Usage: python write_interbotix_bags.py OUT_DIR N_EPISODES [--cameras HxW]  -> writes
OUT_DIR/<id>/ and OUT_DIR/expected.npz with the normalized arrays athena_ros should read back.
"""

import argparse
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

ARM = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]
FOLLOWER = ARM + ["gripper", "left_finger", "right_finger"]
LEADER = ARM + ["gripper", "left_finger", "right_finger"]
TS = get_typestore(Stores.ROS2_JAZZY)
JointState = TS.types["sensor_msgs/msg/JointState"]
Header = TS.types["std_msgs/msg/Header"]
Time = TS.types["builtin_interfaces/msg/Time"]
Image = TS.types["sensor_msgs/msg/Image"]
CAMERAS = ["cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist"]
CAMERA_PERIOD_NS = 33_333_333
CAMERA_START_NS = 1_050_000_000  # 50 ms after the first joint state


def header(t_ns, frame=""):
    return Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=frame)


def joint_state(names, positions, t_ns):
    return JointState(header=header(t_ns), name=list(names), position=np.asarray(positions, float),
                      velocity=np.zeros(len(names)), effort=np.zeros(0))


def frame(cam, waist, shape):
    """An RGB frame: dark background, a bright square at a place set by the waist angle."""
    h, w = shape
    img = np.full((h, w, 3), 30, np.uint8)
    img[:, :, CAMERAS.index(cam) % 3] = 60
    cx = int(np.clip((0.5 + waist) * w, 0, w - 1))
    cy = h // 2
    r = max(2, h // 8)
    img[max(0, cy - r):cy + r, max(0, cx - r):cx + r] = (250, 220, 40)
    return img


def image_msg(cam, pixels, t_ns):
    encoding = "bgr8" if cam == "cam_low" else "rgb8"
    data = pixels[:, :, ::-1] if encoding == "bgr8" else pixels
    h, w, _ = pixels.shape
    return Image(header=header(t_ns, f"{cam}_color_optical_frame"), height=h, width=w,
                 encoding=encoding, is_bigendian=0, step=3 * w,
                 data=np.ascontiguousarray(data).reshape(-1))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("n", type=int)
    parser.add_argument("--cameras", default=None, help="HxW of camera frames; none without")
    args = parser.parse_args()
    out, n = args.out, args.n
    shape = tuple(int(v) for v in args.cameras.split("x")) if args.cameras else None
    rng = np.random.default_rng(7)
    expected = {}
    for e in range(n):
        length = 40 + 10 * e
        arms = np.cumsum(rng.normal(scale=0.02, size=(length, 2, 6)), axis=0)
        finger = rng.uniform(0.01844, 0.058, size=(length, 2))  # follower, metres
        leader_grip = rng.uniform(-1.65, -0.8, size=(length, 2))  # leader, radians
        order = list(range(9)) if e % 2 == 0 else list(range(8, -1, -1))
        path = out / f"episode_{e:03d}"
        with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            conns = {
                topic: writer.add_connection(topic, JointState.__msgtype__, typestore=TS)
                for topic in ("/follower_left/joint_states", "/follower_right/joint_states",
                              "/leader_left/joint_states", "/leader_right/joint_states")
            }
            cams = {
                cam: writer.add_connection(f"/{cam}/camera/color/image_rect_raw",
                                           Image.__msgtype__, typestore=TS)
                for cam in (CAMERAS if shape else ())
            }
            events = []  # (bag time, connection, serialized message), written in time order
            end_ns = 1_000_000_000 + (length - 1) * 20_000_000
            for c_ns in range(CAMERA_START_NS, end_ns + 1, CAMERA_PERIOD_NS):
                t = min(length - 1, (c_ns - 1_000_000_000) // 20_000_000)
                for cam, conn in cams.items():
                    msg = image_msg(cam, frame(cam, arms[t, 0, 0], shape), c_ns)
                    events.append((c_ns, conn, TS.serialize_cdr(msg, Image.__msgtype__)))
            for t in range(length):
                t_ns = 1_000_000_000 + t * 20_000_000
                for k, side in enumerate(("left", "right")):
                    follower = [*arms[t, k], 0.0, finger[t, k], -finger[t, k]]
                    leader = [*arms[t, k] + 0.01, leader_grip[t, k], 0.0, 0.0]
                    for topic, names, values, dt in (
                        (f"/follower_{side}/joint_states", FOLLOWER, follower, 0),
                        (f"/leader_{side}/joint_states", LEADER, leader, 1000),
                    ):
                        msg = joint_state([names[i] for i in order],
                                          [values[i] for i in order], t_ns + dt)
                        events.append((t_ns + dt, conns[topic],
                                       TS.serialize_cdr(msg, JointState.__msgtype__)))
            for stamp, conn, raw in sorted(events, key=lambda e: e[0]):
                writer.write(conn, stamp, raw)
        grip_state = (finger - 0.01844) / (0.058 - 0.01844)
        grip_action = (leader_grip + 1.65) / (-0.8 + 1.65)
        qpos = np.concatenate([arms[:, 0], grip_state[:, :1], arms[:, 1], grip_state[:, 1:]], 1)
        action = np.concatenate([arms[:, 0] + 0.01, grip_action[:, :1],
                                 arms[:, 1] + 0.01, grip_action[:, 1:]], 1)
        expected[f"{path.name}/qpos"] = qpos
        expected[f"{path.name}/actions"] = action
    np.savez(out / "expected.npz", **expected)


if __name__ == "__main__":
    main()
