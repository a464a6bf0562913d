#!/usr/bin/env python3
"""The arm in the simulator: lock-step speed over ROS against in-process, and the
demonstrator levels' returns and success rates (the table behind
``oil_nodes.sim.arm.PandaPush``'s random_return and expert_return).

Speed: sim_bridge (lock-step, task panda_push: the Franka Panda, 8 physics steps
per control step) and the expert demonstrator as separate processes, the evaluate
action running N seeded episodes, against the same demonstrator stepping the same
task in-process, in the same run (the machine is shared: the ratio is the figure).
The demonstrator's commands are trajectory_msgs/JointTrajectory, as a joint
trajectory controller takes them. Also the rate realtime mode holds, and the reacher's
lock-step rate over ROS in the same run (the DDS round trip this machine allows now) with
the 1-minute load average.

Levels: each demonstrator level and uniform-random joint targets, in-process,
seeds 0..N-1: mean return, normalized score, success rate (block within 3 cm).

Writes benchmarks/results/arm.json and prints it as one JSON line.

    python benchmarks/arm_bench.py [--quick] [--episodes N] [--level-seeds N] [--out PATH]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from common import RESULTS as RESULTS_DIR, emit, ros_environment
from oil_nodes.sim.demonstrators import make_demonstrator
from oil_nodes.sim.evaluate import random_policy, run_episode
from oil_nodes.sim.tasks import make_task
from sim_bench import in_process, over_ros, realtime_rate

TASK = "panda_push"
RESULTS = RESULTS_DIR / "arm.json"


def levels(seeds: int) -> dict:
    task = make_task(TASK)
    out = {}
    for level in [*task.plugin.levels, "uniform"]:
        actor = random_policy(task) if level == "uniform" else make_demonstrator(TASK, level)
        returns, successes = [], []
        for seed in range(seeds):
            returns.append(run_episode(task, actor, seed).return_)
            successes.append(task.succeeded)
        mean = float(np.mean(returns))
        out[level] = {"mean_return": round(mean, 3), "std_return": round(float(np.std(returns)), 3),
                      "normalized": round(task.normalized_score(mean), 1),
                      "success_rate": round(float(np.mean(successes)), 3)}
    task.close()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer episodes (a smoke run)")
    ap.add_argument("--episodes", type=int, default=120, help="episodes for the speed comparison (about 4000 steps)")
    ap.add_argument("--level-seeds", type=int, default=50, help="seeds per demonstrator level")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    episodes, seeds = (4, 4) if args.quick else (args.episodes, args.level_seeds)
    ros_environment()
    with tempfile.TemporaryDirectory(prefix="arm_bench_") as tmp:
        logs = Path(tmp)
        ros_rate, ros_steps = over_ros(TASK, episodes, logs, command_timeout_s=30.0)
        local_rate, local_steps = in_process(TASK, episodes)
        realtime = realtime_rate(TASK, 2.0 if args.quick else 5.0, logs)
        # The same loop on the reacher (sim_bench's task), in the same run: what this machine's
        # DDS round trip allows now (it is shared: absolute rates move with its load).
        reacher_rate, _ = over_ros("reacher", 4 if args.quick else 20, logs, command_timeout_s=30.0)
        load = os.getloadavg()[0]
    record = {
        "benchmark": "arm", "task": TASK, "quick": args.quick,
        "speed": {"episodes": episodes, "steps": ros_steps, "ros_lockstep_steps_per_s": round(ros_rate, 1),
                  "in_process_steps_per_s": round(local_rate, 1), "ros_over_in_process": round(ros_rate / local_rate, 4),
                  "target_ros_lockstep_steps_per_s": 500, "realtime_states_per_s": round(realtime, 2),
                  "control_rate_hz": make_task(TASK).spec.rate_hz,
                  "reacher_ros_lockstep_steps_per_s": round(reacher_rate, 1),
                  "arm_over_reacher_ros": round(ros_rate / reacher_rate, 4), "load_average_1min": round(load, 2)},
        "levels": {"seeds": seeds, "by_level": levels(seeds)},
    }
    assert local_steps == ros_steps, (local_steps, ros_steps)  # the same episodes both ways
    emit(record, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
