#!/usr/bin/env python3
"""Lock-step closed-loop speed over ROS against the same task stepped in-process.

sim_bridge (lock-step) and the expert demonstrator run as separate processes;
the evaluate action runs N seeded episodes; control steps per second of wall
time are compared with the same demonstrator stepping the same task
in-process, in the same run (this machine is shared and noisy: the ratio is
the figure). Also the rate realtime mode holds (states per second of wall
time against the spec's rate; no command comes, so zeros are held). Writes
benchmarks/results/sim.json and prints it as one JSON line.

    python benchmarks/sim_bench.py [--quick] [--out PATH]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from common import RESULTS as RESULTS_DIR, emit, ros_environment
from oil_nodes import procs
from oil_nodes.nodes.clients import SimClient, client_node
from oil_nodes.sim.demonstrators import make_demonstrator
from oil_nodes.sim.evaluate import evaluate
from oil_nodes.sim.tasks import BUNDLED, make_task

RESULTS = RESULTS_DIR / "sim.json"


def over_ros(task: str, episodes: int, logs: Path) -> tuple[float, int]:
    sim = procs.start("sim_bridge", {"task": task, "mode": "lockstep"}, logs / f"{task}_sim.log")
    demo = procs.start("demonstrator", {"task": task, "level": "expert"}, logs / f"{task}_demo.log")
    try:
        with client_node("sim_bench") as (node, executor):
            client = SimClient(node, executor)
            client.wait_ready()
            client.evaluate(1, first_seed=999)  # warm-up: discovery, first allocations
            t0 = time.perf_counter()
            res = client.evaluate(episodes, first_seed=0)
            wall = time.perf_counter() - t0
    finally:
        procs.stop(demo, sim)
    if not res.success:
        raise RuntimeError(f"{task}: {res.message}")
    steps = int(sum(res.result.lengths))
    return steps / wall, steps


def realtime_rate(task: str, seconds: float, logs: Path) -> float:
    """States per second that sim_bridge publishes in realtime mode, over ``seconds`` of wall time."""
    from sensor_msgs.msg import JointState

    sim = procs.start("sim_bridge", {"task": task, "mode": "realtime", "auto_reset": True}, logs / f"{task}_rt.log")
    arrivals: list[float] = []
    try:
        with client_node("sim_bench_rt") as (node, executor):
            node.create_subscription(JointState, "/joint_states", lambda _: arrivals.append(time.perf_counter()), 100)
            deadline = time.perf_counter() + 60
            while len(arrivals) < 10 and time.perf_counter() < deadline:  # warm-up
                executor.spin_once(timeout_sec=0.05)
            arrivals.clear()
            end = time.perf_counter() + seconds
            while time.perf_counter() < end:
                executor.spin_once(timeout_sec=0.05)
    finally:
        procs.stop(sim)
    if len(arrivals) < 2:
        raise RuntimeError(f"{task}: realtime mode published {len(arrivals)} states in {seconds:g} s")
    return (len(arrivals) - 1) / (arrivals[-1] - arrivals[0])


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
        spec_rate = make_task(task).spec.rate_hz
        held = realtime_rate(task, 2.0 if args.quick else 10.0, logs)
        results[task] = {"episodes": episodes[task], "steps": ros_steps,
                         "ros_lockstep_steps_per_s": round(ros_rate, 1),
                         "in_process_steps_per_s": round(local_rate, 1),
                         "ros_over_in_process": round(ros_rate / local_rate, 4),
                         "realtime_hz": round(held, 2), "realtime_over_spec_rate": round(held / spec_rate, 4)}
    emit({"benchmark": "sim", "quick": args.quick, "tasks": results}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
