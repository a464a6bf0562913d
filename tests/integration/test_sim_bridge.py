"""sim_bridge and demonstrators as separate processes over real DDS."""

import json

import numpy as np
import pytest
from oil_msgs.action import Evaluate
from oil_msgs.msg import EpisodeEvent
from oil_msgs.srv import StepSim
from rclpy.action import ActionClient
from rosbags.highlevel import AnyReader
from rosgraph_msgs.msg import Clock
from rosutil import spin_until
from sensor_msgs.msg import JointState
from simsys import logs, sim_system
from std_srvs.srv import SetBool

from conftest import REPO
from oil_nodes.nodes.clients import call, send_goal, wait_future
from oil_nodes.nodes.collect import collect
from oil_nodes.sim.corpora import PlannedEpisode
from oil_nodes.sim.demonstrators import make_demonstrator
from oil_nodes.sim.evaluate import evaluate
from oil_nodes.sim.tasks import make_task


@pytest.mark.parametrize("task, seeds", [("reacher", 5), ("inverted_double_pendulum", 2)])
def test_expert_reaches_reference_over_ros_and_matches_in_process(tmp_path, ros_domain, task, seeds):
    with sim_system(tmp_path, ros_domain, task) as (node, executor, client, _):
        feedback = []
        res = client.evaluate(seeds, first_seed=0, policy_id="expert", feedback=feedback.append, command_timeout_s=30.0)
        spin_until(executor, lambda: len(feedback) >= seeds, 30.0)  # the feedback topic may trail the result
    assert res.success, res.message + logs(tmp_path)
    r = res.result
    assert list(r.seeds) == list(range(seeds)) and len(feedback) == seeds
    assert [f.episodes_done for f in feedback] == list(range(1, seeds + 1))
    assert r.normalized_score >= 95, (r.normalized_score, list(r.returns))
    assert set(r.outcomes) <= {"truncated", "terminated"}
    # The same demonstrator in-process, same seeds: the very same episodes.
    local = evaluate(make_task(task), make_demonstrator(task, "expert"), seeds)
    np.testing.assert_allclose(r.returns, local.returns, rtol=0, atol=1e-9)
    assert list(r.lengths) == list(local.lengths)


def test_same_seed_same_episode_and_clock_never_runs_backwards(tmp_path, ros_domain):
    with sim_system(tmp_path, ros_domain, "reacher", level="biased") as (node, executor, client, _):
        clock, events = [], []
        node.create_subscription(Clock, "/clock", lambda m: clock.append(m.clock.sec * 10**9 + m.clock.nanosec), 100)
        node.create_subscription(EpisodeEvent, "/episode", events.append, 100)
        # Two goals at once: the second is refused while the first runs (they would end each other's episodes).
        goal = Evaluate.Goal(num_episodes=3, first_seed=7, command_timeout_s=30.0)
        futures = [client.evaluate_client.send_goal_async(goal) for _ in range(2)]
        handles = [wait_future(executor, f, 30.0, "evaluate goal") for f in futures]
        assert [h.accepted for h in handles] == [True, False]
        first = wait_future(executor, handles[0].get_result_async(), 120.0, "evaluate").result
        second = client.evaluate(3, first_seed=7, command_timeout_s=30.0)
        spin_until(executor, lambda: len(events) >= 12, 30.0)
    assert list(first.result.returns) == list(second.result.returns)
    assert len(set(first.result.returns)) == 3  # three different episodes
    assert len(clock) >= 6 * 51 and all(b > a for a, b in zip(clock, clock[1:])), "clock must strictly increase"
    starts = [e for e in events if e.event == EpisodeEvent.START]
    ends = [e for e in events if e.event == EpisodeEvent.END]
    assert [e.seed for e in starts] == [7, 8, 9, 7, 8, 9]
    stamp = lambda e: e.header.stamp.sec * 10**9 + e.header.stamp.nanosec  # noqa: E731
    for end, nxt in zip(ends, starts[1:]):
        assert stamp(nxt) > stamp(end)
    assert [e.steps for e in ends] == [50] * 6 and [e.outcome for e in ends] == ["truncated"] * 6


def test_dead_command_publisher_ends_episode_with_timeout(tmp_path, ros_domain):
    from oil_nodes import procs

    with sim_system(tmp_path, ros_domain, "inverted_double_pendulum") as (node, executor, client, running):
        action = ActionClient(node, Evaluate, "/sim_bridge/evaluate")
        states = []
        node.create_subscription(JointState, "/joint_states", states.append, 100)
        handle = send_goal(executor, action, Evaluate.Goal(num_episodes=2, first_seed=0, command_timeout_s=0.5))
        result_future = handle.get_result_async()
        assert spin_until(executor, lambda: len(states) > 5, 60)  # the first episode runs
        procs.stop(running["demonstrator"])  # the policy node dies mid-episode
        res = wait_future(executor, result_future, 60, "evaluate").result
    assert not res.success
    assert "timed out: no command for 0.5 s" in res.message
    assert list(res.result.outcomes) == ["timeout", "timeout"]
    assert 0 < res.result.lengths[0] < 1000 and res.result.lengths[1] == 0


def test_a_state_the_policy_missed_is_sent_again_until_answered(tmp_path, ros_domain):
    """As if the first state went to a policy not yet listening: it ignores the first two copies."""
    from std_msgs.msg import Float64MultiArray

    with sim_system(tmp_path, ros_domain, "reacher", level="") as (node, executor, client, _):
        states = []
        commands = node.create_publisher(Float64MultiArray, "/reacher/commands", 10)

        def answer(msg):
            states.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            if len(states) > 2:
                commands.publish(Float64MultiArray(data=[0.0, 0.0]))

        node.create_subscription(JointState, "/joint_states", answer, 10)
        res = client.evaluate(2, first_seed=3, command_timeout_s=30.0)
    assert res.success, res.message + logs(tmp_path)
    assert list(res.result.seeds) == [3, 4] and list(res.result.outcomes) == ["truncated", "truncated"]
    assert states[0] == states[1] == states[2], "the first state is sent again with its stamp"
    zero = evaluate(make_task("reacher"), lambda obs: np.zeros(2), seeds=[3, 4])
    np.testing.assert_allclose(res.result.returns, zero.returns, atol=1e-9)
    assert "running the episode again" not in logs(tmp_path)


def test_evaluation_waits_for_a_policy_that_starts_after_it(tmp_path, ros_domain):
    """The evaluation is sent first; the policy node starts afterwards (seconds to import and
    configure): its first state is answered once it is up, and the episodes are the in-process ones.
    Before that, an evaluation canceled mid-episode lets the bridge go at once, for the next goal."""
    import time

    from oil_nodes import procs

    with sim_system(tmp_path, ros_domain, "reacher", level="") as (node, executor, client, running):
        action = ActionClient(node, Evaluate, "/sim_bridge/evaluate")
        waiting = send_goal(executor, action, Evaluate.Goal(num_episodes=2, first_seed=0, command_timeout_s=30.0))
        wait_future(executor, waiting.cancel_goal_async(), 30, "cancel")
        t0 = time.monotonic()
        canceled = wait_future(executor, waiting.get_result_async(), 30, "canceled evaluate").result
        assert time.monotonic() - t0 < 5.0 and "canceled after 0 episode(s)" in canceled.message, canceled.message
        handle = send_goal(executor, action, Evaluate.Goal(num_episodes=2, first_seed=11, command_timeout_s=30.0))
        result_future = handle.get_result_async()
        running["demonstrator"] = procs.start("demonstrator", {"task": "reacher", "level": "expert"},
                                              tmp_path / "demonstrator.log")
        res = wait_future(executor, result_future, 120, "evaluate").result
    assert res.success, res.message + logs(tmp_path)
    local = evaluate(make_task("reacher"), make_demonstrator("reacher", "expert"), [11, 12])
    np.testing.assert_allclose(res.result.returns, local.returns, rtol=0, atol=1e-9)


def test_realtime_mode_steps_one_control_period_per_tick(tmp_path, ros_domain):
    """The rate it holds on this machine is measured by benchmarks/sim_bench.py."""
    with sim_system(tmp_path, ros_domain, "reacher", mode="realtime", auto_reset=True) as (node, executor, client, _):
        stamps = []
        node.create_subscription(JointState, "/joint_states",
                                 lambda msg: stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec), 100)
        assert spin_until(executor, lambda: len(stamps) > 10, 30.0)
        stamps.clear()
        assert spin_until(executor, lambda: len(stamps) > 100, 60.0)  # across a reset (50-step episodes)
    steps = np.diff(stamps)
    # 20 ms of sim time per control step; a reset advances the clock by one period too.
    assert set(steps.tolist()) == {20_000_000}


def test_reset_pause_and_step_services(tmp_path, ros_domain):
    with sim_system(tmp_path, ros_domain, "reacher", level="") as (node, executor, client, _):
        res = client.reset(seed=42, label="expert", source="test")
        assert res.success and res.seed == 42 and res.episode == 0
        pause = node.create_client(SetBool, "/sim_bridge/pause")
        step = node.create_client(StepSim, "/sim_bridge/step")
        # Refused steps change nothing, so they may be resent; the step that counts is sent once.
        refused = call(executor, step, StepSim.Request(steps=3), "step")
        assert not refused.success and "not paused" in refused.message
        assert call(executor, pause, SetBool.Request(data=True), "pause").success
        stepped = wait_future(executor, step.call_async(StepSim.Request(steps=3)), 10, "step")
        assert stepped.success and stepped.control_step == 3
        nxt = client.reset()  # no seed: the bridge's own sequence continues
        assert nxt.seed == 43 and nxt.episode == 1


def read_bag(path):
    with AnyReader([path]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        counts = {t: 0 for t in topics}
        stamps = {"/joint_states": set(), "/target": set()}
        events, last = [], -1
        monotonic = True
        for conn, t, raw in reader.messages():
            counts[conn.topic] += 1
            monotonic &= t >= last
            last = t
            if conn.topic == "/episode":
                events.append(reader.deserialize(raw, conn.msgtype))
            if conn.topic in stamps:
                stamp = reader.deserialize(raw, conn.msgtype).header.stamp
                stamps[conn.topic].add((stamp.sec, stamp.nanosec))
        defs = {c.topic: c.msgdef.data for c in reader.connections}
    return topics, counts, events, monotonic, defs, {t: len(s) for t, s in stamps.items()}


def test_recorded_bags_read_back_with_topics_counts_and_markers(tmp_path, ros_domain):
    plan = [PlannedEpisode(5, "expert", "expert"), PlannedEpisode(6, "random", "unlabelled"),
            PlannedEpisode(7, "delayed", "unlabelled")]
    log = collect("reacher", plan, tmp_path / "bags", "tiny", log=lambda *_: None)
    assert [e["seed"] for e in log["episodes"]] == [5, 6, 7]
    steps = sum(e["steps"] for e in log["episodes"])
    for storage in ("mcap", "db3"):
        topics, counts, events, monotonic, defs, distinct = read_bag(tmp_path / "bags" / f"tiny_{storage}")
        assert topics == {"/joint_states": "sensor_msgs/msg/JointState", "/target": "geometry_msgs/msg/PointStamped",
                          "/reacher/commands": "std_msgs/msg/Float64MultiArray", "/reward": "std_msgs/msg/Float64",
                          "/episode": "oil_msgs/msg/EpisodeEvent"}
        assert monotonic
        # One state per step plus each episode's initial state; a reward per step. A state the
        # demonstrator did not answer within resend_after_s (a busy machine) is sent again with the
        # same stamp, so the distinct stamps are what must add up.
        assert distinct["/joint_states"] == distinct["/target"] == steps + 3
        assert counts["/joint_states"] >= steps + 3 and counts["/target"] >= steps + 3
        assert counts["/reward"] == steps
        assert counts["/reacher/commands"] >= steps
        starts = [e for e in events if e.event == 0]
        ends = [e for e in events if e.event == 1]
        assert [(e.seed, e.label) for e in starts] == [(5, "expert"), (6, "unlabelled"), (7, "unlabelled")]
        assert [e.source for e in starts] == ["demonstrator:expert", "demonstrator:random", "demonstrator:delayed"]
        assert [round(e.episode_return, 9) for e in ends] == [round(e["return"], 9) for e in log["episodes"]]
        # The custom type's definition travels in the bag.
        assert "episode_return" in defs["/episode"]
    assert not list((tmp_path / "bags").glob(".*partial"))


@pytest.mark.parametrize("name", ["reacher_mixed", "reacher_history", "inverted_double_pendulum_mixed",
                                  "inverted_double_pendulum_history"])
def test_bundled_bags_match_their_collection_log(name):
    manifest = json.loads((REPO / "bags" / f"{name}.json").read_text())
    episodes = manifest["episodes"]
    labels = {e["label"] for e in episodes}
    assert labels == ({"expert", "unlabelled"} if name.endswith("mixed") else {"unlabelled"})
    for storage in ("mcap", "db3"):
        topics, counts, events, monotonic, _, _ = read_bag(REPO / "bags" / f"{name}_{storage}")
        assert monotonic
        ends = [e for e in events if e.event == 1]
        assert [(e.seed, e.steps) for e in ends] == [(e["seed"], e["steps"]) for e in episodes]
        assert counts["/reward"] == sum(e["steps"] for e in episodes)
