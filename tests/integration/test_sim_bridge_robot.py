"""sim_bridge on a robot description, as a real process over DDS: a user's own task from a
package outside this repository (found through its entry point), JointTrajectory commands
checked by joint name, JointState in the MJCF's order, /tf of the named bodies; and the Panda
pushing its block with the expert demonstrator over ROS."""

import os

from geometry_msgs.msg import PointStamped
from oil_msgs.msg import EpisodeEvent
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosutil import ros_node, spin_until
from sensor_msgs.msg import JointState
from simsys import logs, sim_system
from std_msgs.msg import Float64MultiArray
from tf2_msgs.msg import TFMessage
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from oil_nodes import procs
from oil_nodes.nodes.clients import SimClient
from oil_nodes.sim.demonstrators import make_demonstrator
from oil_nodes.sim.evaluate import evaluate
from oil_nodes.sim.tasks import make_task
from user_task_package import write_user_package

RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def trajectory(names, positions):
    msg = JointTrajectory(joint_names=list(names))
    msg.points = [JointTrajectoryPoint(positions=[float(p) for p in positions])]
    msg.points[0].time_from_start.nanosec = 20_000_000
    return msg


def test_a_users_task_from_its_own_package_runs_in_sim_bridge(tmp_path, ros_domain):
    site = write_user_package(tmp_path / "site")
    env = {"PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    log = tmp_path / "sim_bridge.log"
    bridge = procs.start("sim_bridge", {"task": "slider_reach", "mode": "lockstep"}, log, env=env)
    try:
        with ros_node("test_client", ros_domain) as (node, executor):
            states, tfs, targets, events = [], [], [], []
            node.create_subscription(JointState, "/joint_states", states.append, RELIABLE)
            node.create_subscription(TFMessage, "/tf", tfs.append, RELIABLE)
            node.create_subscription(PointStamped, "/slider/target", targets.append, RELIABLE)
            node.create_subscription(EpisodeEvent, "/episode", events.append, RELIABLE)
            command = node.create_publisher(JointTrajectory, "/slider/joint_trajectory", RELIABLE)
            client = SimClient(node, executor)
            client.wait_ready(60.0)
            spin_until(executor, lambda: command.get_subscription_count() > 0, 20.0)
            assert client.reset(seed=5).success
            assert spin_until(executor, lambda: states and targets and tfs, 20.0), logs(tmp_path)
            # The robot description lists [wrist, slide]; the MJCF's order is [slide, wrist].
            assert list(states[0].name) == ["slide", "wrist"]
            first = states[-1].header.stamp

            # A joint the model lacks: refused by name, nothing applied (no step, no new stamp).
            command.publish(trajectory(["slide", "elbow"], [0.2, 0.0]))
            assert spin_until(executor, lambda: "elbow" in log.read_text(), 10.0), logs(tmp_path)
            assert "['elbow'] are not joints this robot commands" in log.read_text()
            spin_until(executor, lambda: False, 0.5)
            assert all(s.header.stamp == first for s in states)

            # Lock-step: each JointTrajectory (joints by name, any order) drives one control step.
            goal = targets[-1].point.x
            answered = set()

            def answer():
                stamp = (states[-1].header.stamp.sec, states[-1].header.stamp.nanosec)
                if stamp not in answered:
                    answered.add(stamp)
                    command.publish(trajectory(["wrist", "slide"], [0.0, goal]))

            ended = lambda: any(e.event == EpisodeEvent.END for e in events)  # noqa: E731
            assert spin_until(executor, ended, 30.0, step=answer), logs(tmp_path)
            end = next(e for e in events if e.event == EpisodeEvent.END)
            assert end.outcome == "terminated" and end.seed == 5 and 1 < end.steps < 40, end
            slide = states[-1].position[0]
            assert abs(slide - goal) < 0.01
            last = next(t for t in reversed(tfs) if t.transforms[0].header.stamp == states[-1].header.stamp)
            frames = [(t.header.frame_id, t.child_frame_id) for t in last.transforms]
            assert frames == [("world", "carriage"), ("carriage", "tool")]
            assert abs(last.transforms[0].transform.translation.x - slide) < 1e-9
    finally:
        procs.stop(bridge)


def test_realtime_mode_holds_the_latest_forward_command(tmp_path, ros_domain):
    import time

    site = write_user_package(tmp_path / "site")
    env = {"PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    bridge = procs.start("sim_bridge", {"task": "slider_reach", "mode": "realtime", "command_timeout_s": 30.0},
                         tmp_path / "sim_bridge.log", env=env)
    try:
        with ros_node("test_client", ros_domain) as (node, executor):
            states, events = [], []
            node.create_subscription(JointState, "/joint_states", lambda m: states.append((time.monotonic(), m)),
                                     RELIABLE)
            node.create_subscription(EpisodeEvent, "/episode", events.append, RELIABLE)
            command = node.create_publisher(Float64MultiArray, "/slider/commands", RELIABLE)
            client = SimClient(node, executor)
            client.wait_ready(60.0)
            spin_until(executor, lambda: command.get_subscription_count() > 0, 20.0)
            assert client.reset(seed=3).success  # target x -0.25: the carriage never passes it
            assert spin_until(executor, lambda: states, 10.0), logs(tmp_path)
            # Forward command: one value per command.actuators (slide_servo, wrist_servo), sent once, held.
            # The carriage runs from 0 to 0.5, away from the target: the episode runs its 40 steps.
            command.publish(Float64MultiArray(data=[0.5, 0.0]))
            ended = lambda: any(e.event == EpisodeEvent.END for e in events)  # noqa: E731
            assert spin_until(executor, ended, 20.0), logs(tmp_path)
            spin_until(executor, lambda: False, 0.3)
    finally:
        procs.stop(bridge)
    end = next(e for e in events if e.event == EpisodeEvent.END)
    assert end.outcome == "truncated" and end.steps == 40
    positions = [m.position[0] for _, m in states]
    assert abs(positions[-1] - 0.5) < 0.02, positions  # the held command drove the servo there
    # Realtime: 40 control periods of 20 ms take about 0.8 s of wall time, not as fast as it can.
    assert states[-1][0] - states[0][0] > 0.6, states[-1][0] - states[0][0]


def test_panda_expert_pushes_over_ros_as_in_process(tmp_path, ros_domain):
    seeds = 3
    with sim_system(tmp_path, ros_domain, "panda_push") as (_, _, client, _):
        res = client.evaluate(seeds, first_seed=0, policy_id="expert", command_timeout_s=30.0)
    assert res.success, res.message + logs(tmp_path)
    # The push task ends an episode only on success: terminated is success.
    assert list(res.result.outcomes) == ["terminated"] * seeds, list(res.result.outcomes)
    local = evaluate(make_task("panda_push"), make_demonstrator("panda_push", "expert"), seeds)
    assert list(res.result.lengths) == list(local.lengths)
    assert max(abs(a - b) for a, b in zip(res.result.returns, local.returns)) < 1e-9
