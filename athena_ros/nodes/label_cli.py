"""``athena-ros label``: an operator's success/failure label for one rollout, published on
/athena/rollout_labels (what `ros2 topic pub /athena/rollout_labels athena_msgs/msg/RolloutLabel
...` does on a full ROS install)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("episode_id", help="rollout episode id (its bag directory name)")
    verdict = parser.add_mutually_exclusive_group(required=True)
    verdict.add_argument("--success", action="store_true", help="the rollout succeeded (R=+1)")
    verdict.add_argument("--failure", action="store_true", help="the rollout failed (R=-1)")
    parser.add_argument("--note", default="", help="free text stored in the label history")
    parser.add_argument("--topic", default="/athena/rollout_labels", help="labeling topic")


def run(args: argparse.Namespace) -> int:
    from athena_msgs.msg import RolloutLabel

    from athena_ros.episodes.ids import InvalidNameError, validate_name
    from athena_ros.nodes.publish import publish_label

    try:
        validate_name(args.episode_id)
    except InvalidNameError as exc:
        print(f"athena-ros label: {exc}")
        return 2
    label = RolloutLabel(episode_id=args.episode_id, success=bool(args.success),
                         source=RolloutLabel.SOURCE_OPERATOR, note=args.note)
    matched = publish_label(label, args.topic)
    verdict = "success" if args.success else "failure"
    if not matched:
        print(f"published {verdict} for {args.episode_id}, but no labeler is listening")
        return 1
    print(f"published {verdict} for {args.episode_id} to {matched} subscriber(s)")
    return 0
