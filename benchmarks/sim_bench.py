#!/usr/bin/env python3
"""Lock-step closed-loop speed over ROS against the same task stepped in-process.

sim_bridge (lock-step) and the expert demonstrator run as separate processes;
the evaluate action runs N seeded episodes; control steps per second of wall
time are compared with the same demonstrator stepping the same task
in-process, in the same run (this machine is shared and noisy: the ratio is
the figure). Writes benchmarks/results/sim.json and prints it as one JSON line.

    python benchmarks/sim_bench.py [--quick] [--out PATH]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import rclpy

from common import RESULTS as RESULTS_DIR, emit, ros_environment
from oil_nodes import procs
from oil_nodes.nodes.clients import SimClient
from oil_nodes.sim.demonstrators import make_demonstrator
from oil_nodes.sim.evaluate import evaluate
from oil_nodes.sim.tasks import BUNDLED, make_task

RESULTS = RESULTS_DIR / "sim.json"


def over_ros(task: str, episodes: int, logs: Path) -> tuple[float, int]:
    sim = procs.start("sim_bridge", {"task": task, "mode": "lockstep"}, logs / f"{task}_sim.log")
    demo = procs.start("demonstrator", {"task": task, "level": "expert"}, logs / f"{task}_demo.log")
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("sim_bench", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        client = SimClient(node, executor)
        client.wait_ready()
        client.evaluate(1, first_seed=999)  # warm-up: discovery, first allocations
        t0 = time.perf_counter()
        res = client.evaluate(episodes, first_seed=0)
        wall = time.perf_counter() - t0
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        procs.stop(demo, sim)
    if not res.success:
        raise RuntimeError(f"{task}: {res.message}")
    steps = int(sum(res.result.lengths))
    return steps / wall, steps


def in_process(task_name: str, episodes: int) -> tuple[float, int]:
    task, demo = make_task(task_name), make_demonstrator(task_name, "expert")
    evaluate(task, demo, [999])
    t0 = time.perf_counter()
    summary = evaluate(task, demo, episodes)
    wall = time.perf_counter() - t0
    steps = int(sum(summary.lengths))
    return steps / wall, steps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few episodes (what the tests run)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    ros_environment()
    episodes = {"reacher": 4 if args.quick else 40, "inverted_double_pendulum": 1 if args.quick else 5}
    logs = Path(tempfile.mkdtemp(prefix="oil_sim_bench_"))
    results = {}
    for task in BUNDLED:  # the locomotion tasks have no analytic demonstrators
        ros_rate, ros_steps = over_ros(task, episodes[task], logs)
        local_rate, local_steps = in_process(task, episodes[task])
        results[task] = {"episodes": episodes[task], "steps": ros_steps,
                         "ros_lockstep_steps_per_s": round(ros_rate, 1),
                         "in_process_steps_per_s": round(local_rate, 1),
                         "ros_over_in_process": round(ros_rate / local_rate, 4)}
    emit({"benchmark": "sim", "quick": args.quick, "tasks": results}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
