"""MuJoCo tasks, demonstrators and in-process evaluation (no ROS)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from oil_nodes.sim import (
    LEVELS,
    evaluate,
    make_demonstrator,
    make_flawed_demonstrator,
    make_skill_demonstrator,
    make_task,
    random_policy,
    run_episode,
)
from oil_nodes.sim.demonstrators import LEVEL_FLAWS, linearize, skill_flaws
from oil_nodes.sim.tasks import BUNDLED, TASKS, config_path
from oil_nodes.spec import TaskSpec

# The locomotion tasks: tests/unit/test_locomotion.py; the camera tasks (their demonstrators act on
# a privileged spec): tests/unit/test_sim_camera.py.
TASK_NAMES = [n for n in BUNDLED if not TASKS[n].cameras]
# Seeds for the quality checks (held out from the reference seeds 0..99).
SEEDS = {"reacher": range(1000, 1010), "inverted_double_pendulum": range(1000, 1004)}


@pytest.fixture(scope="module", params=TASK_NAMES)
def task(request):
    t = make_task(request.param)
    yield t
    t.close()


def rollout(task, act, seed, steps=None):
    """Observations, actions and rewards of one episode, from the spec path."""
    reset = getattr(act, "reset", None)
    if reset:
        reset(seed)
    act = getattr(act, "act", act)
    task.reset(seed)
    obs, acts, rews = [], [], []
    while not task.done and (steps is None or len(rews) < steps):
        o = task.observation()
        a = act(o)
        obs.append(o)
        acts.append(a)
        rews.append(task.step(a).reward)
    return np.array(obs), np.array(acts), np.array(rews)


# ---- the task ----------------------------------------------------------------


def test_task_shape_matches_model_and_spec(task):
    spec = task.spec
    assert config_path(task.name).name == f"{task.name}.yaml"
    assert math.isclose(spec.rate_hz, 1.0 / task.dt)
    assert math.isclose(task.dt, task.model.opt.timestep * task.frame_skip)
    expected_joints = {"reacher": ("joint0", "joint1"), "inverted_double_pendulum": ("slider", "hinge", "hinge2")}
    assert task.joint_names == expected_joints[task.name]
    assert list(task.action_low) == list(spec.action.low) and list(task.action_high) == list(spec.action.high)
    task.reset(0)
    obs = task.observation()
    assert obs.shape == (spec.obs_dim,) and obs.dtype == np.float64
    # The observation is the joint state (field-major) plus the extra topics.
    names, pos, vel, eff = task.joint_state()
    assert names == task.joint_names and pos.shape == vel.shape == eff.shape == (len(names),)
    extras = [v for src in spec.observation if not src.is_named
              for v in (task.extra_messages()[src.topic][f] for f in src.fields)]
    joints = [j for src in spec.observation if src.is_named for j in src.joints]
    idx = [names.index(j) for j in joints]
    np.testing.assert_array_equal(obs, np.concatenate([pos[idx], vel[idx], extras]))


def test_reacher_publishes_the_target_not_its_slide_joints():
    t = make_task("reacher")
    t.reset(3)
    msg = t.latest_messages()["/target"]
    target = t.data.body("target").xpos
    assert (msg.point.x, msg.point.y, msg.point.z) == tuple(target)
    assert msg.header.frame_id == "world"
    assert "target_x" not in t.joint_names
    assert math.hypot(msg.point.x, msg.point.y) < 0.2  # the published goal disc
    t.close()


def test_same_seed_same_episode_bit_for_bit(task):
    demo = make_demonstrator(task.name, "noisy", seed=7)
    a = rollout(task, demo, seed=11, steps=60)
    rollout(task, make_demonstrator(task.name, "random", seed=1), seed=5, steps=30)  # disturb
    b = rollout(task, demo, seed=11, steps=60)
    fresh = make_task(task.name)
    c = rollout(fresh, make_demonstrator(task.name, "noisy", seed=7), seed=11, steps=60)
    fresh.close()
    for x, y, z in zip(a, b, c):
        assert np.array_equal(x, y) and np.array_equal(x, z)
    d = rollout(task, demo, seed=12, steps=60)
    assert not np.array_equal(a[0][0], d[0][0])  # another seed, another start


def test_sim_time_never_goes_backwards(task):
    times = [task.sim_time]
    for seed in (0, 1, 2):
        task.reset(seed)
        times.append(task.sim_time)
        for _ in range(3):
            task.step(np.zeros(task.spec.action_dim))
            times.append(task.sim_time)
    assert all(b >= a for a, b in zip(times, times[1:]))
    assert all(b > a for a, b in zip(times[1::4], times[2::4]))  # a step advances by dt
    ns = task.sim_time_ns
    stamp = task.stamp()
    assert stamp.sec * 10**9 + stamp.nanosec == ns
    assert abs(ns * 1e-9 - task.sim_time) < 1e-9


def test_step_clips_to_actuator_limits_and_checks_actions(task):
    task.reset(0)
    big = np.full(task.spec.action_dim, 5.0)
    task.step(big)
    np.testing.assert_array_equal(task.data.ctrl, task.model.actuator_ctrlrange[:, 1])
    np.testing.assert_array_equal(task.last_action, task.action_high)
    with pytest.raises(ValueError, match="values, expected"):
        task.step(np.zeros(task.spec.action_dim + 1))
    with pytest.raises(ValueError, match="not finite"):
        task.step(np.full(task.spec.action_dim, np.nan))


def test_episode_ends_and_step_after_end_raises():
    t = make_task("reacher")
    t.reset(0)
    results = [t.step([0.0, 0.0]) for _ in range(t.max_episode_steps)]
    assert results[-1].truncated and not any(r.truncated for r in results[:-1])
    assert not any(r.terminated for r in results) and t.done
    with pytest.raises(RuntimeError, match="reset"):
        t.step([0.0, 0.0])
    t.close()
    p = make_task("inverted_double_pendulum")
    res = run_episode(p, random_policy(p, 0), seed=0)
    assert res.outcome == "terminated" and res.length < p.max_episode_steps
    p.close()


def test_spec_that_does_not_fit_the_model_is_refused():
    raw = dict(TaskSpec.load(config_path("reacher")).to_dict())
    with pytest.raises(ValueError, match="rate_hz"):
        make_task("reacher", TaskSpec.from_dict({**raw, "rate_hz": 25}))
    action = {**raw["action"], "high": [2.0, 1.0]}
    with pytest.raises(ValueError, match="ctrlrange"):
        make_task("reacher", TaskSpec.from_dict({**raw, "action": action}))
    obs = [{**raw["observation"][0], "joints": ["joint0", "target_x"]}, raw["observation"][1]]
    with pytest.raises(ValueError, match="target_x"):
        make_task("reacher", TaskSpec.from_dict({**raw, "observation": obs}))
    with pytest.raises(KeyError, match="unknown task"):
        make_task("hopper_typo")


# ---- the demonstrators ---------------------------------------------------------


def test_expert_scores_at_least_95(task):
    summary = evaluate(task, make_demonstrator(task.name, "expert", seed=0), SEEDS[task.name])
    assert summary.normalized_score >= 95.0, summary
    assert all(s >= 80 for s in summary.normalized_scores)


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_every_worse_level_is_below_the_expert(task_name):
    t = make_task(task_name)
    seeds = SEEDS[task_name]
    expert = evaluate(t, make_demonstrator(task_name, "expert"), seeds).normalized_score
    scores = {lv: evaluate(t, make_demonstrator(task_name, lv), seeds).normalized_score
              for lv in LEVELS if lv != "expert"}
    t.close()
    assert set(LEVEL_FLAWS[task_name]) == set(LEVELS)
    for level, score in scores.items():
        assert score < expert - 5.0, (level, score, expert)
    assert abs(scores["random"]) < 10.0, scores


def test_random_policy_scores_about_zero(task):
    seeds = range(20) if task.name == "reacher" else range(10)
    assert abs(evaluate(task, random_policy(task, 0), seeds).normalized_score) < 10.0


def test_skill_knob_improves_steadily():
    t = make_task("reacher")
    scores = [evaluate(t, make_skill_demonstrator("reacher", s), range(1000, 1010)).normalized_score
              for s in (0.0, 0.5, 1.0)]
    t.close()
    assert scores[0] < 15 and 30 < scores[1] < 70 and scores[2] >= 95, scores
    assert skill_flaws("reacher", 1.0) == LEVEL_FLAWS["reacher"]["expert"]
    assert make_demonstrator("reacher", "skill:0.25").flaws == skill_flaws("reacher", 0.25)
    with pytest.raises(ValueError):
        make_demonstrator("reacher", "skill:1.5")
    with pytest.raises(KeyError):
        make_demonstrator("reacher", "sloppy")


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_actions_within_limits_for_every_level(task_name):
    t = make_task(task_name)
    rng = np.random.default_rng(0)
    for level in list(LEVELS) + ["skill:0.3"]:
        demo = make_demonstrator(task_name, level, seed=3)
        demo.reset(0)
        _, acts, _ = rollout(t, demo, seed=0, steps=40)
        wild = [demo.act(t.observation() + rng.normal(0, 50, t.spec.obs_dim)) for _ in range(5)] if not t.done else []
        for a in list(acts) + wild:
            assert a.shape == (t.spec.action_dim,)
            assert np.all(a >= t.action_low) and np.all(a <= t.action_high), (level, a)
    with pytest.raises(ValueError, match="values, expected"):
        make_demonstrator(task_name).act(np.zeros(t.spec.obs_dim + 1))
    t.close()


def test_fractional_delay_interpolates_observations():
    d = make_flawed_demonstrator("reacher", delay=1.5)
    e = make_flawed_demonstrator("reacher")
    obs = [np.full(6, float(i)) * 0.01 + np.array([0, 0, 0, 0, 0.1, 0.1]) for i in range(4)]
    d.reset(0)
    for o in obs:
        d.act(o)
    np.testing.assert_allclose(d._delayed(1.5), 0.5 * (obs[2] + obs[1]))
    # With no flaw the demonstrator is exactly the expert law.
    e.reset(0)
    x = make_demonstrator("reacher", "expert")
    x.reset(0)
    assert np.array_equal(e.act(obs[0]), x.act(obs[0]))


def test_pendulum_linearization_matches_the_rk4_control_step():
    t = make_task("inverted_double_pendulum")
    A, B = linearize(t)
    m, d = t.model, mujoco.MjData(t.model)
    nv = m.nv

    def step(x, u):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.ctrl[:] = x[:nv], x[nv:], u
        mujoco.mj_step(m, d, nstep=t.frame_skip)
        return np.concatenate([d.qpos, d.qvel])

    eps, x0 = 1e-6, np.zeros(2 * nv)
    A_fd = np.stack([(step(x0 + eps * e, [0.0]) - step(x0 - eps * e, [0.0])) / (2 * eps) for e in np.eye(2 * nv)], 1)
    B_fd = (step(x0, [eps]) - step(x0, [-eps])) / (2 * eps)
    np.testing.assert_allclose(A, A_fd, atol=2e-3)
    np.testing.assert_allclose(B[:, 0], B_fd, atol=2e-3)
    t.close()


def test_evaluate_is_deterministic_and_summarizes():
    t = make_task("reacher")
    a = evaluate(t, make_demonstrator("reacher", "noisy", seed=2), [4, 5, 6])
    b = evaluate(t, lambda s: make_demonstrator("reacher", "noisy", seed=2), [4, 5, 6], factory=True)
    assert a.returns == b.returns and a.lengths == (50, 50, 50)
    assert math.isclose(a.mean, float(np.mean(a.returns)))
    assert math.isclose(a.normalized_score, t.normalized_score(a.mean))
    assert [e.outcome for e in a.episodes] == ["truncated"] * 3
    short = run_episode(t, make_demonstrator("reacher"), seed=4, max_steps=10)
    assert short.length == 10 and short.outcome == "max_steps"
    t.close()
