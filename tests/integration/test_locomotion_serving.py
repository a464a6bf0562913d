"""The locomotion tasks over ROS: sim_bridge serves each one, policy_server
serves a learner snapshot as an oil checkpoint, and the evaluate action's
returns equal in-process evaluation on the same seeds.

The snapshot is written by benchmarks/learners.py's own code from a real
stable-baselines3 PPO (1024 steps of training: a policy that moves, not a
good one); what is checked is that the robot-shaped topics (JointState,
Odometry, TwistStamped) carry exactly what the policy needs.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from simsys import logs, sim_system

from conftest import REPO
from oil_nodes import procs
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.sim import evaluate, make_task
from oil_nodes.snapshots import load_snapshot

STEPS = 150  # per episode, both sides


def learner_snapshot(task: str, path: Path) -> Path:
    from stable_baselines3.common.vec_env import VecNormalize

    spec = importlib.util.spec_from_file_location("learners", REPO / "benchmarks" / "learners.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["learners"] = mod
    spec.loader.exec_module(mod)
    ln = mod.LEARNERS[task]
    torch.manual_seed(0)
    vecnorm = VecNormalize(mod._make_env(ln, 0), norm_reward=False)
    model = mod.build_model(ln, vecnorm, 0, n_steps=512, batch_size=128, n_epochs=2)
    model.learn(1024)
    mod.write_snapshot(path, model, vecnorm, ln, 1, int(model.num_timesteps))
    return path


@pytest.mark.parametrize("task", ["hopper", "walker2d", "halfcheetah", "ant"])
def test_a_served_snapshot_scores_over_ros_as_in_process(tmp_path, ros_domain, task):
    snap = load_snapshot(learner_snapshot(task, tmp_path / "snapshot.safetensors"))
    ckpt_path = snap.save_checkpoint(tmp_path / "ppo.safetensors")
    checkpoint = Checkpoint.load(ckpt_path)
    local = evaluate(make_task(task), checkpoint.act, range(40, 42), max_steps=STEPS)
    with sim_system(tmp_path, ros_domain, task, level=None) as (node, executor, client, running):
        running["policy_server"] = procs.start("policy_server", {"checkpoint": str(ckpt_path), "use_sim_time": True},
                                               tmp_path / "policy_server.log")
        res = client.evaluate(2, first_seed=40, policy_id=checkpoint.policy_id, max_episode_steps=STEPS)
    assert res.success, res.message + logs(tmp_path)
    assert list(res.result.lengths) == list(local.lengths)
    np.testing.assert_allclose(res.result.returns, local.returns, atol=1e-6)
    assert res.result.normalized_score == pytest.approx(local.normalized_score, abs=1e-6)
