"""``athena-ros label``: an operator's success/failure label for one rollout, and the labeler's
verdict on it.

Calls the labeler's ``/labeler/label`` service (athena_msgs/srv/LabelRollout,
:func:`athena_ros.nodes.labeler.call_labeler`) and prints its answer. Exit status: 0 the label
was written into the bag; 1 the labeler rejected it (unknown episode, a demo, unreadable
metadata, ...; the reason is printed); 2 invalid episode id; 3 pending (the episode is still
recording, or its recorder is gone and the bag awaits recovery: the label is journaled and
written later); 4 no labeler answered within ``--timeout``.
(`ros2 topic pub /athena/rollout_labels athena_msgs/msg/RolloutLabel ...` labels without an
answer; the verdict is then only in the labeler's log and on /diagnostics.)
"""

from __future__ import annotations

import argparse

EXIT_WRITTEN, EXIT_REJECTED, EXIT_INVALID, EXIT_PENDING, EXIT_NO_LABELER = 0, 1, 2, 3, 4


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = ("exit status: 0 written, 1 rejected by the labeler, 2 invalid id, "
                     "3 pending (episode still recording or awaiting recovery), 4 no labeler")
    parser.add_argument("episode_id", help="rollout episode id (its bag directory name)")
    verdict = parser.add_mutually_exclusive_group(required=True)
    verdict.add_argument("--success", action="store_true", help="the rollout succeeded (R=+1)")
    verdict.add_argument("--failure", action="store_true", help="the rollout failed (R=-1)")
    parser.add_argument("--note", default="", help="free text stored in the label history")
    parser.add_argument("--dataset", default="",
                        help="dataset the episode belongs to (default: the labeler's)")
    parser.add_argument("--service", default="/labeler/label",
                        help="the labeler's LabelRollout service")
    parser.add_argument("--timeout", type=float, default=10.0,
                        help="seconds to wait for a labeler to answer")


def run(args: argparse.Namespace) -> int:
    from athena_ros.episodes.ids import InvalidNameError, validate_name

    try:
        validate_name(args.episode_id)
    except InvalidNameError as exc:
        print(f"athena-ros label: {exc}")
        return EXIT_INVALID
    from athena_msgs.msg import RolloutLabel
    from athena_msgs.srv import LabelRollout

    from athena_ros.nodes.labeler import call_labeler

    request = LabelRollout.Request(
        episode_id=args.episode_id, success=bool(args.success),
        source=RolloutLabel.SOURCE_OPERATOR, note=args.note, dataset=args.dataset,
    )
    response = call_labeler(request, args.service, args.timeout)
    verdict = "success" if args.success else "failure"
    if response is None:
        print(f"athena-ros label: no labeler answered on {args.service} within "
              f"{args.timeout:g} s; is the labeler running (ros2 run athena_ros labeler) on "
              f"this ROS_DOMAIN_ID? Nothing was labeled.")
        return EXIT_NO_LABELER
    if response.status == LabelRollout.Response.STATUS_WRITTEN:
        print(f"{verdict} for {args.episode_id}: {response.reason}")
        return EXIT_WRITTEN
    if response.status == LabelRollout.Response.STATUS_PENDING:
        print(f"{verdict} for {args.episode_id} is pending, not yet written: {response.reason}")
        return EXIT_PENDING
    print(f"athena-ros label: {verdict} for {args.episode_id} rejected: {response.reason}")
    return EXIT_REJECTED
