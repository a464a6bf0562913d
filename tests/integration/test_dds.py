"""Two processes exchange oil_msgs messages and a spec-built observation over real DDS."""

import sys
from pathlib import Path

from geometry_msgs.msg import PointStamped
from oil_msgs.msg import EpisodeEvent, EvaluationResult
from rosutil import ros_node, spin_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from conftest import CONFIG

HELPER = Path(__file__).parent / "helpers" / "observation_echo.py"


def test_observation_and_oil_msgs_cross_processes(ros_domain, processes):
    peer = processes(sys.executable, HELPER, CONFIG / "example_arm.yaml")
    observations, results = [], []
    with ros_node("test_dds", ros_domain) as (node, executor):
        node.create_subscription(Float64MultiArray, "/oil_test/observation", lambda m: observations.append(list(m.data)), 10)
        node.create_subscription(EvaluationResult, "/oil_test/result", results.append, 10)
        joints = node.create_publisher(JointState, "/joint_states", 10)
        target = node.create_publisher(PointStamped, "/target", 10)
        events = node.create_publisher(EpisodeEvent, "/episode", 10)

        def publish():
            # Joint order differs from the spec's: the peer must pick by name.
            js = JointState(name=["elbow", "wrist", "shoulder"], position=[0.2, 9.0, 0.1], velocity=[2.0, 9.0, 1.0])
            js.header.stamp = node.get_clock().now().to_msg()
            joints.publish(js)
            pt = PointStamped()
            pt.point.x, pt.point.y = 0.5, -0.25
            target.publish(pt)

        assert spin_until(executor, lambda: observations, 30.0, step=publish), (
            "no observation came back; peer output:\n" + (peer.poll() is not None and peer.stdout.read() or "(running)"))
        assert observations[-1] == [0.1, 0.2, 1.0, 2.0, 0.5, -0.25]

        event = EpisodeEvent(event=EpisodeEvent.END, episode=3, task="arm_reach", label="expert",
                             seed=42, outcome="truncated", steps=50, episode_return=-4.5)
        assert spin_until(executor, lambda: results, 10.0, step=lambda: events.publish(event))
        result = results[-1]
        assert result.policy_id == "echo:expert" and result.task == "arm_reach"
        assert list(result.seeds) == [42] and list(result.lengths) == [51] and list(result.outcomes) == ["truncated"]
        assert abs(result.returns[0] - sum([0.1, 0.2, 1.0, 2.0, 0.5, -0.25])) < 1e-12
