"""Online-learner snapshots (benchmarks/learners.py) as oil policies and checkpoints.

A real stable-baselines3 PPO (untrained, but with VecNormalize statistics
from a short rollout) is written as a snapshot by the learner's own code;
loaded back it must act as stable-baselines3 does, up to the float16 rounding
of the committed weights, and as an oil checkpoint exactly as the snapshot.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from oil_nodes.checkpoint import Checkpoint
from oil_nodes.learn import TanhGaussianPolicy
from oil_nodes.learn.gaussian import GaussianPolicy
from oil_nodes.sim import make_task
from oil_nodes.snapshots import SnapshotError, load_snapshot

REPO = Path(__file__).resolve().parent.parent.parent


def learners_module():
    spec = importlib.util.spec_from_file_location("learners", REPO / "benchmarks" / "learners.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["learners"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module", params=["hopper", "ant", "hopper_sac"])
def learner(request, tmp_path_factory):
    """(sb3 model, VecNormalize, snapshot path) for a PPO built as the learner builds it."""
    from stable_baselines3.common.vec_env import VecNormalize

    mod = learners_module()
    ln = mod.LEARNERS[request.param]  # hopper: PPO 256x256 relu; ant: PPO 64x64 tanh; hopper_sac: SAC
    vecnorm = VecNormalize(mod._make_env(ln, 0), norm_obs=ln.norm_obs, norm_reward=False, gamma=ln.hyper["gamma"])
    if ln.algo == "sac":
        model = mod.build_model(ln, vecnorm, 0, learning_starts=100, buffer_size=2000, batch_size=64)
        model.learn(300)
    else:
        model = mod.build_model(ln, vecnorm, 0, n_steps=256, batch_size=64, n_epochs=2)
        model.learn(512)  # VecNormalize statistics and one update of the weights
    path = tmp_path_factory.mktemp("snap") / "snapshot_0001.safetensors"
    mod.write_snapshot(path, model, vecnorm, ln, 1, int(model.num_timesteps))
    return model, vecnorm, path, ln.task


def observations(task_name, n=40, seed=0):
    task = make_task(task_name)
    task.reset(seed)
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n and not task.done:
        out.append(task.observation())
        task.step(rng.uniform(-1, 1, task.spec.action_dim))
    task.close()
    return np.array(out)


def test_a_snapshot_acts_as_stable_baselines3_does(learner):
    model, vecnorm, path, task = learner
    snap = load_snapshot(path)
    sac = snap.meta["algo"] == "sac"
    assert isinstance(snap.policy, TanhGaussianPolicy if sac else GaussianPolicy)
    assert snap.task == task and snap.index == 1
    if not sac:
        assert snap.policy.activation == {"hopper": "relu", "ant": "tanh"}[task]
    obs = observations(task)
    act = snap.act_fn()
    want, _ = model.predict(vecnorm.normalize_obs(obs), deterministic=True)
    got = np.array([act(o) for o in obs])
    np.testing.assert_allclose(got, np.clip(want, -1, 1), atol=5e-3)  # float16 weights
    # The float16 rounding is kept, not undone: the weights are exactly float16 values.
    w = snap.policy.layers[0].weight.detach().numpy()
    np.testing.assert_array_equal(w, w.astype(np.float16).astype(np.float32))
    # The stochastic actions are the learner's: seeded, in the box, spread by the learned std.
    actor = snap.act_fn(stochastic=True, seed=3)
    actor.reset(7)
    a1 = np.array([actor(o) for o in obs])
    actor.reset(7)
    a2 = np.array([actor(o) for o in obs])
    np.testing.assert_array_equal(a1, a2)  # an episode's noise depends on its seed only
    actor.reset(8)
    assert not np.array_equal(np.array([actor(o) for o in obs]), a1)
    assert np.all(np.abs(a1) <= 1.0) and not np.allclose(a1, got)
    a1 = np.clip(a1, -0.99, 0.99)  # away from the limits, where the two tanh Jacobians' epsilons differ
    sb3_obs = torch.as_tensor(vecnorm.normalize_obs(obs), dtype=torch.float32)
    with torch.no_grad():
        if sac:
            mean, log_std, _ = model.actor.get_action_dist_params(sb3_obs)
            dist = model.actor.action_dist.proba_distribution(mean, log_std)
        else:
            dist = model.policy.get_distribution(sb3_obs)
        sb3_log_prob = dist.log_prob(torch.as_tensor(a1, dtype=torch.float32)).numpy()
        ours = snap.policy.log_prob(torch.as_tensor(snap.normalizer.normalize(obs), dtype=torch.float32),
                                    torch.as_tensor(a1, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(ours, sb3_log_prob, rtol=0.02, atol=0.05)


def test_a_snapshot_is_a_servable_oil_checkpoint(learner, tmp_path):
    _, _, path, task = learner
    snap = load_snapshot(path)
    ckpt = Checkpoint.load(snap.save_checkpoint(tmp_path / "ppo.ckpt"))
    assert ckpt.algorithm == "ppo" and ckpt.spec.task == task and ckpt.metrics["snapshot_index"] == 1
    obs = observations(task)
    act = snap.act_fn()
    np.testing.assert_allclose(ckpt.act_batch(obs), np.array([act(o) for o in obs]), atol=1e-6)  # batched float32
    actions = np.clip(np.random.default_rng(1).normal(size=(len(obs), ckpt.spec.action_dim)), -1, 1)
    with torch.no_grad():
        want = snap.policy.log_prob(torch.as_tensor(snap.normalizer.normalize(obs), dtype=torch.float32),
                                    torch.as_tensor(actions, dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(ckpt.log_prob(obs, actions), want, rtol=1e-6)


def test_a_snapshot_of_another_shape_is_refused(learner, tmp_path):
    _, _, path, task = learner
    other = "ant" if task == "hopper" else "hopper"
    with pytest.raises(SnapshotError, match="do not match"):
        load_snapshot(path, spec=make_task(other).spec)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    with pytest.raises(SnapshotError, match="not a safetensors file"):
        load_snapshot(bad)
