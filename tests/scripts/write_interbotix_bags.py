"""Write ALOHA demos the way the Interbotix ROS 2 stack lays them out, with rosbags only.

Independent of athena_ros on purpose (a bag from "another tool"): follower and leader joint
states under their xs_sdk names, raw gripper units, no athena custom_data. Every other episode
lists the joints in another order, as a second recording setup might.

Usage: python write_interbotix_bags.py OUT_DIR N_EPISODES  -> writes OUT_DIR/<id>/ and
OUT_DIR/expected.npz with the normalized arrays athena_ros should read back.
"""

import sys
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


def joint_state(names, positions, t_ns):
    header = Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id="")
    return JointState(header=header, name=list(names), position=np.asarray(positions, float),
                      velocity=np.zeros(len(names)), effort=np.zeros(0))


def main() -> None:
    out, n = Path(sys.argv[1]), int(sys.argv[2])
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
                        writer.write(conns[topic], t_ns + dt,
                                     TS.serialize_cdr(msg, JointState.__msgtype__))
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
