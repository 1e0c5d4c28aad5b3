"""The ROS 2 workspace works — our interfaces cross a real DDS graph, the package is
where `ros2 run` looks, and the repository builds as a colcon workspace."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from tests.ros_required import require

require("rclpy")

from athena_msgs.msg import (  # noqa: E402
    CurationResult,
    DemoScore,
    EpisodeEvent,
    PolicyUpdate,
    RolloutLabel,
    TaskCount,
)
from athena_msgs.srv import Curate  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from tests.rosgraph import ros_context, spin_until  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.ros


def _curation_result() -> CurationResult:
    result = CurationResult(
        dataset="sim_demo", method="athena", ratio=0.25, checkpoint_id="ab12", rollouts_used=7
    )
    result.header.stamp = Time(sec=5, nanosec=6)
    result.header.frame_id = "curator"
    result.demos = [
        DemoScore(episode_id="demo_0001", task="lift_right", score=0.75, kept=True),
        DemoScore(episode_id="demo_0002", task="lift_left", score=-1.5e-3, kept=False),
    ]
    result.tasks = [
        TaskCount(task="lift_right", total=1, kept=1),
        TaskCount(task="lift_left", total=1, kept=0),
    ]
    return result


def _policy_update() -> PolicyUpdate:
    update = PolicyUpdate(
        checkpoint_path="/tmp/policy.pt",
        checkpoint_id="cd34",
        dataset="sim_demo",
        trained_on_all=False,
        retained_ids=["demo_0001", "demo_0003"],
        curation_method="athena",
        steps=1200,
        final_loss=0.0421,
    )
    update.header.stamp = Time(sec=9, nanosec=10)
    return update


MESSAGES = {
    "RolloutLabel": RolloutLabel(
        episode_id="rollout_0007",
        success=True,
        source=RolloutLabel.SOURCE_OPERATOR,
        stamp=Time(sec=1, nanosec=2),
        note="clean handover",
    ),
    "EpisodeEvent": EpisodeEvent(
        episode_id="demo_0001",
        dataset="sim_demo",
        task="transfer_cube",
        kind=EpisodeEvent.KIND_DEMO,
        event=EpisodeEvent.EVENT_SAVED,
        path="bags/sim_demo/demo_0001",
        length=250,
        stamp=Time(sec=3, nanosec=4),
    ),
    "CurationResult": _curation_result(),
    "PolicyUpdate": _policy_update(),
}


@pytest.mark.parametrize("name", sorted(MESSAGES))
def test_message_crosses_the_graph_intact(name: str) -> None:
    sent = MESSAGES[name]
    received = []
    qos = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    with ros_context() as context:
        talker = rclpy_node("talker", context)
        listener = rclpy_node("listener", context)
        publisher = talker.create_publisher(type(sent), f"/test/{name}", qos)
        listener.create_subscription(type(sent), f"/test/{name}", received.append, qos)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(talker)
        executor.add_node(listener)
        publisher.publish(sent)
        assert spin_until(executor, lambda: bool(received)), f"{name} never arrived"
        executor.shutdown()
    assert received[0] == sent


def test_curate_service_round_trip() -> None:
    requests = []

    def handle(request: Curate.Request, response: Curate.Response) -> Curate.Response:
        requests.append(request)
        response.success = True
        response.message = f"curating {request.dataset} with {request.method}"
        response.result = _curation_result()
        return response

    with ros_context() as context:
        server = rclpy_node("curator", context)
        client_node = rclpy_node("operator", context)
        server.create_service(Curate, "curator/curate", handle)
        client = client_node.create_client(Curate, "curator/curate")
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(server)
        executor.add_node(client_node)
        assert spin_until(executor, client.service_is_ready), "service never appeared"
        future = client.call_async(Curate.Request(dataset="sim_demo", method="athena", ratio=0.5))
        assert spin_until(executor, future.done), "no response"
        executor.shutdown()
    response = future.result()
    assert requests[0].ratio == 0.5
    assert response.success and response.message == "curating sim_demo with athena"
    assert response.result == _curation_result()


def rclpy_node(name: str, context):
    import rclpy

    return rclpy.create_node(name, context=context)


def test_ament_index_resolves_inside_the_venv() -> None:
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    prefix = Path(get_package_prefix("athena_ros"))
    assert prefix == Path(sys.prefix)
    assert (Path(get_package_share_directory("athena_ros")) / "package.xml").is_file()
    for executable in ("sim_robot", "recorder", "labeler", "curator", "finetuner", "policy_runner"):
        path = prefix / "lib" / "athena_ros" / executable
        assert path.is_file() and path.stat().st_mode & stat.S_IXUSR, path
    assert Path(get_package_prefix("athena_msgs")) == Path(sys.prefix)


@pytest.mark.slow
def test_colcon_workspace_builds_the_executable_layout(tmp_path: Path) -> None:
    colcon = shutil.which("colcon", path=str(Path(sys.prefix) / "bin"))
    assert colcon, "colcon is installed by `make setup` (test extra)"
    src = tmp_path / "src"
    shutil.copytree(REPO / "msgs", src / "athena_msgs")
    package = src / "athena_ros"
    package.mkdir(parents=True)
    for name in ("pyproject.toml", "setup.py", "package.xml", "README.md"):
        shutil.copy(REPO / name, package / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(REPO / "athena_ros", package / "athena_ros", ignore=ignore)
    shutil.copytree(REPO / "config", package / "config", ignore=ignore)

    env = dict(os.environ, PATH=f"{Path(sys.prefix) / 'bin'}{os.pathsep}{os.environ['PATH']}")
    build = subprocess.run(
        [colcon, "build", "--cmake-args", "-DBUILD_TESTING=OFF",
         f"-DPython3_EXECUTABLE={sys.executable}"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600,
    )
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]

    install = tmp_path / "install"
    curator = install / "athena_ros" / "lib" / "athena_ros" / "curator"
    assert curator.is_file() and curator.stat().st_mode & stat.S_IXUSR
    marker = install / "athena_ros" / "share" / "ament_index" / "resource_index" / "packages"
    assert (marker / "athena_ros").is_file()
    # The workspace's own athena_msgs, not the venv's, is what a sourced workspace imports.
    script = "import athena_msgs.msg, athena_ros; print(athena_msgs.__file__, athena_ros.__file__)"
    probe = subprocess.run(
        ["sh", "-c", f". {install}/setup.sh && cd / && {sys.executable} -c '{script}'"],
        env=env, capture_output=True, text=True, timeout=60,
    )
    assert probe.returncode == 0, probe.stderr
    msgs_file, ros_file = probe.stdout.split()
    assert msgs_file.startswith(str(install)) and ros_file.startswith(str(install))
