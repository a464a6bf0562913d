#!/usr/bin/env python3
"""What the Panda push needs for behavioural cloning to reach the expert: a study, in-process.

The pipeline's BC-expert reaches 23 % success on the arm (arm_pipeline.json), the
expert 100 %. This script asks why, outside the pipeline: it records N expert episodes
in-process (seeds 0..N-1), trains a plain deterministic MLP (256x256, MSE on a tanh
output, Adam 1e-3, batch 256) for S steps, and scores it on 20 held-out seeds, for
each combination of

* the observation: the spec's vector as it is (joint positions and velocities, block
  and goal x, y), or with the fingertip's link (panda0_link7) position from forward
  kinematics, the block relative to it and the goal relative to the block (what a
  `tf:` entry and the difference of two entries would give);
* the action: the absolute joint targets scaled from the spec's box, or the target
  relative to the measured joint position (a - q), scaled by its largest magnitude
  in the data times 1.5.

The pipeline's learners do not (yet) offer either; the figures say which to build.

Writes benchmarks/results/arm_parameterization.json and prints it as one JSON line.

    python benchmarks/arm_parameterization.py [--runs 50:10000 150:6000] [--eval-seeds 20]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import torch

from common import RESULTS as RESULTS_DIR, emit
from oil_nodes.sim.demonstrators import make_demonstrator
from oil_nodes.sim.evaluate import run_episode
from oil_nodes.sim.tasks import make_task

TASK = "panda_push"
RESULTS = RESULTS_DIR / "arm_parameterization.json"
EVAL_SEED0 = 7000  # as arm_pipeline's held-out seeds


class Features:
    """The spec's observation vector, optionally with the fingertip link's position and
    the block and goal relative to it (forward kinematics from the joint positions)."""

    def __init__(self, task, extra: bool):
        self.task, self.extra = task, extra
        names = task.spec.observation_names()
        self.joints = [a.rsplit("/", 1)[1] for a in task.spec.action.names()]
        self.q_idx = np.array([names.index(f"/joint_states/position/{j}") for j in self.joints])
        self.block = np.array([names.index("/tf/world/block/position.x"), names.index("/tf/world/block/position.y")])
        self.goal = np.array([names.index("/tf/world/goal/position.x"), names.index("/tf/world/goal/position.y")])
        self.data = mujoco.MjData(task.model)
        self.qadr = np.array([task.model.joint(j).qposadr[0] for j in self.joints])
        self.link = task.model.body("panda0_link7").id

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if not self.extra:
            return obs
        self.data.qpos[self.qadr] = obs[self.q_idx]
        mujoco.mj_kinematics(self.task.model, self.data)
        tip = self.data.xpos[self.link]
        block, goal = obs[self.block], obs[self.goal]
        return np.concatenate([obs, tip, block - tip[:2], goal - block])


def expert_data(task, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    demo = make_demonstrator(TASK, "expert")
    obs, act = [], []

    class Recorder:
        spec = getattr(demo, "spec", None) or task.spec

        def reset(self, seed):
            if hasattr(demo, "reset"):
                demo.reset(seed)

        def act(self, o):
            a = np.asarray(demo.act(o), dtype=np.float64)
            obs.append(np.asarray(o, dtype=np.float64).copy())
            act.append(a.copy())
            return a

    for seed in range(episodes):
        run_episode(task, Recorder(), seed)
    return np.array(obs), np.array(act)


def study(task, obs, act, steps: int, extra: bool, relative: bool, eval_seeds: int, seed: int = 0) -> dict:
    torch.manual_seed(seed)
    feats = Features(task, extra)
    x = np.array([feats(o) for o in obs])
    mean, std = x.mean(0), x.std(0) + 1e-3
    low, high = np.asarray(task.spec.action.low), np.asarray(task.spec.action.high)
    if relative:
        residual = act - obs[:, feats.q_idx]
        scale = np.abs(residual).max(0) * 1.5
        target = residual / scale
    else:
        target = (act - low) / (high - low) * 2 - 1
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                              torch.nn.ReLU(), torch.nn.Linear(256, act.shape[1]))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    xs = torch.tensor((x - mean) / std, dtype=torch.float32)
    ys = torch.tensor(np.clip(target, -0.999, 0.999), dtype=torch.float32)
    t0 = time.perf_counter()
    for _ in range(steps):
        rows = torch.randint(0, len(xs), (256,))
        loss = ((torch.tanh(net(xs[rows])) - ys[rows]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    train_s = time.perf_counter() - t0

    def policy(o):
        with torch.no_grad():
            u = torch.tanh(net(torch.tensor((feats(o) - mean) / std, dtype=torch.float32))).double().numpy()
        a = o[feats.q_idx] + u * scale if relative else low + (u + 1) / 2 * (high - low)
        return np.clip(a, low, high)

    successes, returns = [], []
    for s in range(EVAL_SEED0, EVAL_SEED0 + eval_seeds):
        returns.append(run_episode(task, policy, s).return_)
        successes.append(task.succeeded)
    return {"success_rate": round(float(np.mean(successes)), 3),
            "normalized": round(task.normalized_score(float(np.mean(returns))), 1),
            "final_loss": round(float(loss.detach()), 6), "train_s": round(train_s, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", default=["50:10000", "150:6000"],
                    help="EPISODES:STEPS, expert episodes and training steps of each run")
    ap.add_argument("--eval-seeds", type=int, default=20)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    task = make_task(TASK)
    runs = []
    for run in args.runs:
        episodes, steps = (int(v) for v in run.split(":"))
        obs, act = expert_data(task, episodes)
        row = {"expert_episodes": episodes, "transitions": len(obs), "steps": steps}
        for extra in (False, True):
            for relative in (False, True):
                key = f"{'tip_features' if extra else 'spec_vector'}+{'relative' if relative else 'absolute'}"
                row[key] = study(task, obs, act, steps, extra, relative, args.eval_seeds)
                print(f"{episodes} episodes, {steps} steps, {key}: {row[key]}", file=sys.stderr, flush=True)
        runs.append(row)
    task.close()
    emit({"benchmark": "arm_parameterization", "task": TASK, "eval_seeds": args.eval_seeds, "runs": runs}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
