"""policy_server as a separate process over real DDS: closed loop against
sim_bridge, safety on bad input, swapping checkpoints, shadow mode on a bag."""

import math
import pickle
import re

import numpy as np
import pytest
from geometry_msgs.msg import PointStamped
from oil_msgs.msg import PolicyDiagnostics
from oil_msgs.srv import LoadPolicy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from rosutil import ros_node, spin_until
from sensor_msgs.msg import JointState
from simsys import logs, sim_system
from std_msgs.msg import Float64MultiArray

from conftest import CONFIG, REPO
from oil_nodes import procs
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest
from oil_nodes.nodes.clients import call, wait_active, wait_future
from oil_nodes.nodes.rosmsg import time_msg
from oil_nodes.sim.evaluate import evaluate
from oil_nodes.sim.tasks import make_task
from oil_nodes.train import train

RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
# Diagnostics keep their last few for a late reader: an evaluation can be over
# before this reader matches (a loaded machine), and sim time then stands still.
DIAGNOSTICS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two small BC policies for the reacher (different seeds) and one for the pendulum."""
    work = tmp_path_factory.mktemp("policies")
    out = {}
    for task in ("reacher", "inverted_double_pendulum"):
        ds = work / f"{task}.oilds"
        ingest([REPO / "bags" / f"{task}_mixed_mcap"], CONFIG / f"{task}.yaml", ds)
        out[task + "_dataset"] = ds
        seeds = (0, 1) if task == "reacher" else (0,)
        for seed in seeds:
            out[f"{task}_{seed}"] = train(ds, "bc", work / f"{task}_{seed}.safetensors", {"steps": 600},
                                          seed=seed)["checkpoint"]
    return out


@pytest.mark.parametrize("task, episodes", [("reacher", 6), ("inverted_double_pendulum", 3)])
def test_closed_loop_over_ros_matches_in_process(tmp_path, ros_domain, trained, task, episodes):
    checkpoint = Checkpoint.load(trained[f"{task}_0"])
    local = evaluate(make_task(task), checkpoint.act, range(300, 300 + episodes))
    with sim_system(tmp_path, ros_domain, task, level=None) as (node, executor, client, running):
        running["policy_server"] = procs.start("policy_server", {"checkpoint": trained[f"{task}_0"],
                                                                 "use_sim_time": True}, tmp_path / "policy_server.log")
        diagnostics = []
        node.create_subscription(PolicyDiagnostics, "/policy_server/diagnostics", diagnostics.append, DIAGNOSTICS)
        # A generous step timeout: this asserts the episodes, not how fast a loaded machine runs them.
        res = client.evaluate(episodes, first_seed=300, policy_id=checkpoint.policy_id, command_timeout_s=30.0)
        spin_until(executor, lambda: diagnostics and diagnostics[-1].commands_published >= sum(res.result.lengths), 30)
    assert res.success, res.message + logs(tmp_path)
    ros = res.result
    assert abs(ros.normalized_score - local.normalized_score) <= 5.0, (ros.normalized_score, local.normalized_score)
    # Same seeds, same deterministic policy, float64 all the way: the same episodes.
    np.testing.assert_allclose(ros.returns, local.returns, atol=1e-6)
    assert diagnostics and all(d.status == "ok" for d in diagnostics), {d.reason for d in diagnostics}
    assert diagnostics[-1].policy_id == checkpoint.policy_id
    assert diagnostics[-1].commands_published >= sum(ros.lengths)
    assert all(d.inference_time_ms > 0 for d in diagnostics)  # how fast: benchmarks/policy_latency.py


class FakeRobot:
    """The test's side of the wire: publishes reacher observations, collects commands and diagnostics."""

    def __init__(self, node):
        self.node = node
        self.joints = node.create_publisher(JointState, "/joint_states", RELIABLE)
        self.target = node.create_publisher(PointStamped, "/target", RELIABLE)
        self.commands, self.diagnostics = [], []
        node.create_subscription(Float64MultiArray, "/reacher/commands", lambda m: self.commands.append(list(m.data)),
                                 RELIABLE)
        node.create_subscription(PolicyDiagnostics, "/policy_server/diagnostics", self.diagnostics.append, RELIABLE)

    def now_ns(self):
        return self.node.get_clock().now().nanoseconds

    def publish(self, position=(0.1, -0.2), velocity=(0.0, 0.0), names=("joint0", "joint1"), stamp_ns=None,
                target=(0.1, 0.1)):
        stamp = time_msg(self.now_ns() if stamp_ns is None else stamp_ns)
        t = PointStamped()
        t.header.stamp, t.point.x, t.point.y = stamp, float(target[0]), float(target[1])
        js = JointState(name=list(names), position=[float(v) for v in position],
                        velocity=[float(v) for v in velocity])
        js.header.stamp = stamp
        self.target.publish(t)
        self.joints.publish(js)

    def wired(self):
        return self.joints.get_subscription_count() > 0 and self.target.get_subscription_count() > 0


def arrived_stale(diagnostics) -> bool:
    return "stale" in diagnostics.reason or " s old" in diagnostics.reason


def send_and_wait(executor, robot, age_ns=0, **kwargs):
    """Publish an observation (stamped ``age_ns`` ago) until a cycle answers it (found by its stamp:
    discovery can still be matching the first ones); return that cycle's diagnostics, once its
    command has come too (a topic of its own, so it may come after the diagnostics). A fresh
    observation that arrived stale is sent again: on a loaded machine delivery can take longer
    than the reacher's max_age_s of 60 ms."""
    sent, commands_before = set(), len(robot.commands)

    def answered():
        return next((d for d in reversed(robot.diagnostics)
                     if d.observation_stamp.sec * 10**9 + d.observation_stamp.nanosec in sent), None)

    for _ in range(20):
        sent.add(robot.now_ns() - age_ns)
        robot.publish(stamp_ns=max(sent), **kwargs)
        if not spin_until(executor, lambda: answered() is not None, 0.5):
            continue
        d = answered()
        if age_ns == 0 and arrived_stale(d):
            sent.clear()
            continue
        if d.status != "no_command":
            assert spin_until(executor, lambda: len(robot.commands) > commands_before, 5.0), "no command came"
        return d
    raise AssertionError("no cycle followed the observations")


@pytest.mark.parametrize("safe_command", ["zero", "hold"])
def test_bad_observations_give_the_safe_command_never_nan(tmp_path, ros_domain, trained, safe_command):
    low, high = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    server = procs.start("policy_server", {"checkpoint": trained["reacher_0"], "safe_command": safe_command,
                                           "stale_periods": 3.0}, tmp_path / "policy_server.log")
    try:
        with ros_node("robot", ros_domain) as (node, executor):
            robot = FakeRobot(node)
            assert spin_until(executor, robot.wired, 30.0), (tmp_path / "policy_server.log").read_text()
            d = send_and_wait(executor, robot)
            assert d.status == "ok" and d.commands_published >= 1
            # Far outside anything seen in training: still within the limits.
            d = send_and_wait(executor, robot, position=(1e6, -1e6), velocity=(1e9, 1e9))
            assert d.status == "ok" and np.all(np.abs(robot.commands[-1]) <= 1.0)
            send_and_wait(executor, robot)  # the last good command, for hold
            good = robot.commands[-1]
            expected_safe = [0.0, 0.0] if safe_command == "zero" else good
            cases = [
                (dict(position=(math.nan, 0.0)), "invalid_observations", "non-finite"),
                (dict(velocity=(0.0, math.inf)), "invalid_observations", "non-finite"),
                (dict(names=("joint0",), position=(0.1,), velocity=(0.0,)), "invalid_observations", "joint1"),
                (dict(age_ns=1_000_000_000), "stale_observations", "old"),
            ]
            for kwargs, counter, words in cases:
                sent = len(robot.commands)
                d = send_and_wait(executor, robot, **kwargs)
                assert d.status == "safe_command" and words in d.reason, (kwargs, d.reason)
                assert getattr(d, counter) >= 1, (kwargs, d)
                spin_until(executor, lambda: len(robot.commands) > sent, 2.0)
                # (a watchdog cycle in between, were the test slow, sends the same safe command)
                assert robot.commands[-1] == pytest.approx(expected_safe), kwargs
            # Observations stop: the watchdog sends the safe command within a few periods.
            before = robot.diagnostics[-1].safe_commands
            assert spin_until(executor, lambda: robot.diagnostics[-1].safe_commands > before, 5.0)
            assert "no new observation" in robot.diagnostics[-1].reason
            for c in robot.commands:
                assert all(math.isfinite(v) for v in c) and np.all(c >= low) and np.all(c <= high), c
    finally:
        procs.stop(server)
    text = (tmp_path / "policy_server.log").read_text()
    assert "non-finite observation values: /joint_states/position/joint0" in text  # a warning names the field
    assert "inactive (shutting down)" in text


def test_lifecycle_configure_activate_deactivate(tmp_path, ros_domain, trained):
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    server = procs.start("policy_server", {"checkpoint": trained["reacher_0"], "autostart": False,
                                           "safe_command": "zero"}, tmp_path / "policy_server.log")
    try:
        with ros_node("manager", ros_domain) as (node, executor):
            change = node.create_client(ChangeState, "/policy_server/change_state")
            state = node.create_client(GetState, "/policy_server/get_state")
            # A transition must not be sent twice; get_state's answer shows that the server
            # also hears the client made before it (see oil_nodes.nodes.clients).
            started = call(executor, state, GetState.Request(), "get_state", timeout_s=120.0)  # torch takes a while
            assert started.current_state.label == "unconfigured"

            def transition(tid):
                req = ChangeState.Request()
                req.transition.id = tid
                assert wait_future(executor, change.call_async(req), 30.0, "change_state").success, tid
                return call(executor, state, GetState.Request(), "get_state").current_state.label

            robot = FakeRobot(node)
            assert transition(Transition.TRANSITION_CONFIGURE) == "inactive"
            assert spin_until(executor, robot.wired, 120.0)
            robot.publish()
            spin_until(executor, lambda: False, 0.5)
            assert robot.commands == []  # configured, not active: nothing is commanded
            assert transition(Transition.TRANSITION_ACTIVATE) == "active"
            assert send_and_wait(executor, robot).status == "ok"
            assert transition(Transition.TRANSITION_DEACTIVATE) == "inactive"
            # deactivating sends the safe command
            assert spin_until(executor, lambda: robot.commands[-1] == [0.0, 0.0], 30), robot.commands[-3:]
            sent = len(robot.commands)
            for _ in range(5):
                robot.publish()
                spin_until(executor, lambda: False, 0.05)
            assert len(robot.commands) == sent
    finally:
        procs.stop(server)


def test_missing_topic_in_timer_mode(tmp_path, ros_domain, trained):
    server = procs.start("policy_server", {"checkpoint": trained["reacher_0"], "mode": "timer",
                                           "safe_command": "zero"}, tmp_path / "policy_server.log")
    try:
        with ros_node("robot", ros_domain) as (node, executor):
            robot = FakeRobot(node)
            assert spin_until(executor, lambda: len(robot.diagnostics) >= 3, 30.0)
            d = robot.diagnostics[-1]
            assert d.status == "safe_command" and d.missing_topics >= 3 and "/joint_states" in d.reason
            assert robot.commands and robot.commands[-1] == [0.0, 0.0]
            spin_until(executor, robot.wired, 10.0)
            ok = lambda: any(x.status == "ok" for x in robot.diagnostics[-3:])  # noqa: E731
            assert spin_until(executor, ok, 10.0, step=robot.publish), [x.reason for x in robot.diagnostics[-3:]]
    finally:
        procs.stop(server)


def crafted_pickle(path, marker):
    """A file that runs code when unpickled (what torch.load of an untrusted file risks)."""

    class Exploit:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    path.write_bytes(pickle.dumps({"policy": Exploit()}))
    return path


def test_load_service_swaps_without_a_missed_cycle_and_refuses_bad_files(tmp_path, ros_domain, trained):
    marker = tmp_path / "code_ran"
    crafted = crafted_pickle(tmp_path / "evil.safetensors", marker)
    first, second = Checkpoint.load(trained["reacher_0"]), Checkpoint.load(trained["reacher_1"])
    server = procs.start("policy_server", {"checkpoint": trained["reacher_0"], "diagnostics_every": 1,
                                           "load_directories": [str(tmp_path)]},  # where the bad files are
                         tmp_path / "policy_server.log")
    try:
        with ros_node("robot", ros_domain) as (node, executor):
            robot = FakeRobot(node)
            load = node.create_client(LoadPolicy, "/policy_server/load")
            assert spin_until(executor, robot.wired, 30.0)
            for bad, words in ((crafted, "not a safetensors file"), (trained["inverted_double_pendulum_0"], "action"),
                               (tmp_path / "nope.safetensors", "no such file")):
                res = call(executor, load, LoadPolicy.Request(checkpoint_path=str(bad)), "load")
                assert not res.success and words in res.message and res.policy_id == first.policy_id, res.message
            assert not marker.exists(), "loading a checkpoint executed code from it"

            # 150 observations, each answered before the next; the swap is asked for after the
            # 50th and has landed by the 100th. Every observation gets its command, from one
            # policy or the other, never a safe command in between.
            answers, future = [], None
            for k in range(150):
                if k == 50:
                    future = load.call_async(LoadPolicy.Request(checkpoint_path=str(trained["reacher_1"])))
                if k == 100:
                    wait_future(executor, future, 60.0, "load")
                answers.append(send_and_wait(executor, robot, position=(0.01 * k, 0.0)))
            assert future.result().success, future.result()
    finally:
        procs.stop(server)
    assert [d.status for d in answers] == ["ok"] * 150, [d.reason for d in answers if d.status != "ok"]
    ids = [d.policy_id for d in answers]
    switch = ids.index(second.policy_id)
    assert 50 <= switch <= 100 and set(ids[:switch]) == {first.policy_id} and set(ids[switch:]) == {second.policy_id}


def test_checkpoint_for_other_topics_is_refused_at_start(tmp_path, ros_domain, trained):
    server = procs.start("policy_server", {"checkpoint": trained["reacher_0"],
                                           "spec": str(CONFIG / "inverted_double_pendulum.yaml")},
                         tmp_path / "policy_server.log")
    assert server.wait(60) == 1
    text = (tmp_path / "policy_server.log").read_text()
    assert "trained for other topics" in text and "rate_hz: 20.0 != 50.0" in text, text


def test_shadow_mode_compares_with_the_recorded_commands(tmp_path, ros_domain, trained):
    checkpoint = Checkpoint.load(trained["reacher_0"])
    ds = Dataset.load(trained["reacher_dataset"])
    offline = np.abs(checkpoint.act_batch(ds.observations) - ds.actions).mean(axis=0)
    bag = REPO / "bags" / "reacher_mixed_mcap"
    with AnyReader([bag]) as reader:
        last_state_ns = max(t for c, t, _ in reader.messages() if c.topic == "/joint_states")  # log time = stamp
    diagnostics = []
    with ros_node("watch", ros_domain) as (node, executor):
        node.create_subscription(PolicyDiagnostics, "/policy_server/diagnostics", diagnostics.append, DIAGNOSTICS)
        server = procs.start("policy_server", {"checkpoint": trained["reacher_0"], "shadow": True,
                                               "use_sim_time": True, "observation_reliable": True},
                             tmp_path / "policy_server.log")
        replay = None
        try:
            wait_active(node, executor)
            replay = procs.start("replay", {"bag": str(bag), "rate": 0.5,
                                            "clock": True, "wait_for_subscribers": True,
                                            "topics": ["/joint_states", "/target", "/reacher/commands"]}, tmp_path / "replay.log")
            assert spin_until(executor, lambda: replay.poll() is not None, 300.0), logs(tmp_path)
            # The server may lag behind the replay: stop it once it has taken the last state.
            served_last = lambda: any(  # noqa: E731
                d.observation_stamp.sec * 10**9 + d.observation_stamp.nanosec == last_state_ns for d in diagnostics[-5:])
            assert spin_until(executor, served_last, 120.0), logs(tmp_path)
        finally:
            procs.stop(server, *([replay] if replay else []))
    assert diagnostics and diagnostics[-1].compared_commands > 0, logs(tmp_path)
    # The final table, once the server has paired the last commands at shutdown. Every recorded
    # command is compared: observations come reliably, and one that arrived late still counts
    # (the comparison is of actions, not of delivery). The bag's commands also answer each
    # episode's last state, so there are more of them than transitions.
    text = (tmp_path / "policy_server.log").read_text()
    compared = int(re.search(r"(\d+) recorded commands compared", text).group(1))
    errors = [float(e) for e in re.findall(r"mean \|error\| ([0-9.]+)", text)]
    assert compared >= len(ds.actions), (compared, len(ds.actions))
    np.testing.assert_allclose(errors, offline, rtol=0.1, atol=0.01)
