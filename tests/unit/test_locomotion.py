"""The locomotion tasks (hopper, walker2d, halfcheetah, ant): what the robot
publishes, assembled through the task spec, is gymnasium's own observation.

Each task runs beside ``gymnasium.make(env_id)`` (the registered env, with its
TimeLimit) from the same seed and the same actions; the spec-built vector must
equal gymnasium's observation bit for bit at every step, and the rewards and
terminations must agree. That is what makes returns comparable with the
literature.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from oil_nodes.sim import make_task
from oil_nodes.sim.tasks import LOCOMOTION, TASKS, normalized_score

STEPS = 400


@pytest.fixture(scope="module", params=LOCOMOTION)
def pair(request):
    d = TASKS[request.param]
    task = make_task(d.name)
    env = gym.make(d.env_id, **dict(d.env_kwargs))
    yield task, env
    task.close()
    env.close()


def test_the_spec_observation_is_gymnasiums_over_a_rollout(pair):
    task, env = pair
    rng = np.random.default_rng(0)
    steps = episodes = 0
    for seed in (0, 1, 2):
        obs, _ = env.reset(seed=seed)
        task.reset(seed)
        assert task.observation().shape == env.observation_space.shape
        np.testing.assert_array_equal(task.observation(), obs)
        while steps < STEPS * (seed + 1):
            # Wide random actions, partly beyond the limits (both sides clip them).
            action = rng.uniform(-1.5, 1.5, size=env.action_space.shape)
            obs, reward, terminated, truncated, _ = env.step(np.clip(action, -1.0, 1.0))
            result = task.step(action)
            steps += 1
            np.testing.assert_array_equal(task.observation(), obs, err_msg=f"step {steps}")
            assert result.reward == reward and result.terminated == terminated
            if terminated or truncated:
                assert task.done
                episodes += 1
                break
    assert steps > 50


def test_velocities_are_clipped_where_gymnasium_clips_them(pair):
    task, env = pair
    env.reset(seed=3)
    task.reset(3)
    for data in (env.unwrapped.data, task.data):
        data.qvel[:] = np.linspace(-25.0, 25.0, data.qvel.size)
    want = env.unwrapped._get_obs()
    np.testing.assert_array_equal(task.observation(), want)
    clips = task.name in ("hopper", "walker2d")
    assert (np.abs(want).max() <= 10.0) == clips


def test_joint_states_name_the_models_joints(pair):
    task, _ = pair
    names, pos, vel, eff = task.joint_state()
    model = task.model
    expected = [model.joint(j).name for j in range(model.njnt) if model.joint(j).name not in task.definition.hidden_joints]
    assert list(names) == expected and len(pos) == len(vel) == len(eff) == len(names)
    assert task.spec.action.joints == task.actuated_joints  # the spec's command order is gymnasium's action order


def test_the_ant_base_is_odometry_in_the_torso_frame_and_a_world_twist():
    task = make_task("ant")
    task.reset(0)
    for _ in range(20):
        task.step(np.full(task.spec.action_dim, 0.5))
    msgs = task.latest_messages()
    odom, world = msgs["/odom"], msgs["/torso/velocity"]
    assert odom.header.frame_id == "world" and odom.child_frame_id == "torso"
    torso = task.data.body("torso")
    q = task.data.qpos
    p = odom.pose.pose
    assert (p.position.x, p.position.y, p.position.z) == tuple(q[:3])
    assert (p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z) == tuple(q[3:7])
    # The same velocity in the two frames: rotate the torso-frame twist into the world.
    import mujoco

    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, q[3:7])
    rot = rot.reshape(3, 3)
    lin_body = np.array([odom.twist.twist.linear.x, odom.twist.twist.linear.y, odom.twist.twist.linear.z])
    lin_world = np.array([world.twist.linear.x, world.twist.linear.y, world.twist.linear.z])
    np.testing.assert_allclose(rot @ lin_body, lin_world, atol=1e-12)
    np.testing.assert_array_equal(lin_world, task.data.qvel[:3])
    assert np.linalg.norm(lin_world) > 0 and torso is not None
    task.close()


def test_normalized_score_is_d4rls():
    assert normalized_score(TASKS["hopper"], 3234.3) == pytest.approx(100.0)
    assert normalized_score(TASKS["hopper"], -20.272305) == pytest.approx(0.0)
    assert normalized_score(TASKS["walker2d"], 1.629008) == pytest.approx(0.0)
    assert normalized_score(TASKS["halfcheetah"], 12135.0) == pytest.approx(100.0)
    assert normalized_score(TASKS["ant"], (3879.7 - 325.6) / 2) == pytest.approx(50.0)
