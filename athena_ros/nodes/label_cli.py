"""``athena-ros label``: an operator's success/failure label for one rollout, and the labeler's
verdict on it.

Calls the labeler's ``/labeler/label`` service (athena_msgs/srv/LabelRollout) and prints its
answer. Exit status: 0 the label was written into the bag; 1 the labeler rejected it (unknown
episode, a demo, unreadable metadata, ...; the reason is printed); 2 invalid episode id;
3 pending (the episode is still recording, or its recorder is gone and the bag awaits recovery:
the label is journaled and written later); 4 no labeler answered within ``--timeout``.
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


def call_labeler(request, service: str, timeout: float):
    """The labeler's response to ``request``, or None if none answered: the service may take
    ``timeout`` s to appear, then two attempts of ``timeout / 2`` s each (the request id makes
    the retry of a lost reply harmless: the labeler writes the label once)."""
    import os

    import rclpy
    from athena_msgs.srv import LabelRollout
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from athena_ros.nodes.common import ServiceCallError, call_service

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    context = Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("athena_label_cli", context=context)
        client = node.create_client(LabelRollout, service)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            return call_service(client, request, timeout_s=timeout / 2, attempts=2,
                                wait_s=timeout,
                                spin=lambda s: executor.spin_once(timeout_sec=s))
        except ServiceCallError:
            return None
    finally:
        rclpy.try_shutdown(context=context)
