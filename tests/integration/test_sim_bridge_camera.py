"""sim_bridge's cameras over real DDS: frames at the camera's rate, stamped like the state, the
same pixels raw and compressed, in lock-step and realtime; the expert drives the camera task."""

from dataclasses import replace

import numpy as np
from rosutil import spin_until
from sensor_msgs.msg import CompressedImage, Image, JointState
from simsys import logs, sim_system

from oil_nodes.camera import preprocess
from oil_nodes.sim.demonstrators import make_demonstrator
from oil_nodes.sim.evaluate import evaluate
from oil_nodes.sim.tasks import make_task

RAW, COMPRESSED = "/camera/top/image_raw", "/camera/top/image_raw/compressed"
stamp = lambda m: m.header.stamp.sec * 10**9 + m.header.stamp.nanosec  # noqa: E731


def subscribe(node):
    got = {"raw": [], "compressed": [], "joints": []}
    node.create_subscription(Image, RAW, got["raw"].append, 1000)
    node.create_subscription(CompressedImage, COMPRESSED, got["compressed"].append, 1000)
    node.create_subscription(JointState, "/joint_states", got["joints"].append, 1000)
    return got


def test_lockstep_frames_every_second_step_raw_and_jpeg_and_the_expert_scores(tmp_path, ros_domain):
    with sim_system(tmp_path, ros_domain, "reacher_camera") as (node, executor, client, _):
        got = subscribe(node)
        res = client.evaluate(2, first_seed=1000, command_timeout_s=30.0)
        spin_until(executor, lambda: len(got["raw"]) >= 52 and len(got["compressed"]) >= 52, 30.0)
    assert res.success, res.message + logs(tmp_path)
    assert res.result.normalized_score >= 90, list(res.result.returns)  # the privileged expert, over ROS
    local = evaluate(make_task("reacher_camera"), make_demonstrator("reacher_camera", "expert"), [1000, 1001])
    np.testing.assert_allclose(res.result.returns, local.returns, rtol=0, atol=1e-9)
    # 25 Hz of a 50 Hz task: a frame at steps 0, 2, ..., 50 of each episode (26), with that step's stamp.
    joints = sorted({stamp(m) for m in got["joints"]})
    raw, jpeg = sorted(got["raw"], key=stamp), sorted(got["compressed"], key=stamp)
    assert len({stamp(m) for m in raw}) == 52 and [stamp(m) for m in raw] == [stamp(m) for m in jpeg]
    # A state resent to a policy that has not answered yet (a loaded machine) carries its frame again, same stamp.
    for episode in (joints[:51], joints[51:]):
        assert sorted({s for s in (stamp(m) for m in raw) if episode[0] <= s <= episode[-1]}) == episode[::2]
    cam = make_task("reacher_camera").cameras[0]
    for r, c in zip(raw[::10], jpeg[::10]):
        assert (r.height, r.width, r.encoding, r.step, len(r.data)) == (84, 84, "rgb8", 252, 84 * 84 * 3)
        assert "jpeg" in c.format and r.header.frame_id == c.header.frame_id == "top_camera"
        exact, lossy = preprocess(replace(cam, type="sensor_msgs/msg/Image"), r), preprocess(cam, c)
        assert np.abs(exact.astype(int) - lossy.astype(int)).mean() < 3  # the same picture, JPEG-compressed


def test_realtime_publishes_frames_at_the_camera_rate(tmp_path, ros_domain):
    with sim_system(tmp_path, ros_domain, "reacher_camera", level="", mode="realtime", auto_reset=True) as (
            node, executor, client, _):
        got = subscribe(node)
        assert spin_until(executor, lambda: len(got["raw"]) >= 10, 30.0), logs(tmp_path)
        got["raw"].clear(), got["joints"].clear()
        spin_until(executor, lambda: False, 2.0)
    frames, states = len(got["raw"]), len(got["joints"])
    assert states > 60, states + logs(tmp_path)  # near 50 Hz even on a loaded machine
    assert abs(frames - states / 2) <= 3 + 0.05 * states, (frames, states)  # half the control rate
    # Each frame carries its control step's stamp (the last one's state may still be in flight).
    assert sorted(stamp(m) for m in got["raw"])[:-1] and \
        set(sorted(stamp(m) for m in got["raw"])[:-1]) <= {stamp(m) for m in got["joints"]}
