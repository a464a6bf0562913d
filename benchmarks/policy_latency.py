#!/usr/bin/env python3
"""Observation-to-command latency of policy_server between separate processes.

For each bundled task: a BC policy trained on the task's bag (the default
architecture; the weights do not matter here) is served by policy_server in
a process of its own. This script plays the robot: it publishes the task's
observation topics at a fixed rate (sensor-data QoS, as a robot driver does)
and takes the commands. A cycle's latency is from publishing its observation
to the first command that arrives before the next cycle starts; a cycle with
no command in its period is late (or dropped, if its command never comes).
The floor on this machine is the same loop against a plain echo node (this
script with --echo, in another process), which answers as soon as all
topics of a stamp are in, with no inference. The model's own inference time
is measured in-process (Checkpoint.act, median). A sweep then raises the
rate until cycles are late, and with --soak-s the server runs at 500 Hz for
that long while its resident memory is sampled.

Writes benchmarks/results/policy_latency.json (printed as one JSON line).

    python benchmarks/policy_latency.py [--quick] [--seconds 60] [--soak-s 600] [--out PATH]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import RESULTS, emit, ros_environment

REPO = Path(__file__).resolve().parents[1]
TASKS = ("reacher", "inverted_double_pendulum")
RATE_HZ = 500
SWEEP_HZ = (500, 1000, 2000, 4000)


def observation_messages(spec, stamp_ns: int) -> list:
    """One message per observation topic of ``spec``, all stamped ``stamp_ns``, small arbitrary values."""
    from geometry_msgs.msg import PointStamped
    from sensor_msgs.msg import JointState

    from oil_nodes.nodes.rosmsg import time_msg

    out = []
    for src in spec.observation:
        if src.type == "sensor_msgs/msg/JointState":
            msg = JointState(name=list(src.joints), position=[0.05] * len(src.joints),
                             velocity=[0.01] * len(src.joints))
        elif src.type == "geometry_msgs/msg/PointStamped":
            msg = PointStamped()
            msg.point.x, msg.point.y = 0.1, -0.1
        else:
            raise ValueError(f"policy_latency: no test message for {src.type} on {src.topic}")
        msg.header.stamp = time_msg(stamp_ns)
        out.append(msg)
    return out


class Robot:
    """The driver: publishes observations on a fixed schedule, timestamps the commands."""

    def __init__(self, node, spec):
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from std_msgs.msg import Float64MultiArray

        from oil_nodes.nodes.rosmsg import message_class

        self.node, self.spec = node, spec
        self.pubs = [node.create_publisher(message_class(s.type), s.topic, qos_profile_sensor_data)
                     for s in spec.observation]
        self.received: list[int] = []
        node.create_subscription(Float64MultiArray, spec.action.topic,
                                 lambda _: self.received.append(time.perf_counter_ns()),
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))

    def answered(self, executor, proc, timeout_s: float = 60.0) -> None:
        """Publish an observation every 50 ms until a command answers one: the node under
        test is up and commanding (a DDS match alone says neither)."""
        deadline = time.monotonic() + timeout_s
        self.received.clear()
        while not self.received:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the node under test did not answer an observation")
            for pub, msg in zip(self.pubs, observation_messages(self.spec, self.node.get_clock().now().nanoseconds)):
                pub.publish(msg)
            executor.spin_once(timeout_sec=0.05)

    def run(self, executor, rate_hz: float, seconds: float) -> dict:
        period = int(1e9 / rate_hz)
        ticks = int(rate_hz * seconds)
        sent: list[int] = []
        self.received.clear()
        overruns = 0  # ticks this driver sent more than a period late (its own stall, not the server's)
        start = time.perf_counter_ns() + 10_000_000
        for k in range(ticks):
            due = start + k * period
            while (wait := due - time.perf_counter_ns()) > 0:
                executor.spin_once(timeout_sec=wait / 1e9)
            now = time.perf_counter_ns()
            overruns += now - due > period
            for pub, msg in zip(self.pubs, observation_messages(self.spec, self.node.get_clock().now().nanoseconds)):
                pub.publish(msg)
            sent.append(now)
        end = time.perf_counter_ns() + 200_000_000  # the last commands
        while time.perf_counter_ns() < end:
            executor.spin_once(timeout_sec=0.01)
        return cycle_figures(np.array(sent), np.array(sorted(self.received)), period, overruns)


def cycle_figures(sent: np.ndarray, received: np.ndarray, period_ns: int, overruns: int) -> dict:
    """Latency of each cycle: its first command before the next cycle; none is a late cycle."""
    bounds = np.append(sent[1:], sent[-1] + period_ns)
    first = np.searchsorted(received, sent)  # first command at or after each send
    answered = (first < len(received)) & (received[np.minimum(first, len(received) - 1)] < bounds)
    latency_ms = (received[first[answered]] - sent[answered]) / 1e6
    return {
        "cycles": int(len(sent)),
        "commands": int(len(received)),
        "late_cycles": int((~answered).sum()),
        "dropped": int(max(0, len(sent) - len(received))),
        "driver_overruns": int(overruns),
        "p50_ms": round(float(np.percentile(latency_ms, 50)), 4) if len(latency_ms) else None,
        "p99_ms": round(float(np.percentile(latency_ms, 99)), 4) if len(latency_ms) else None,
    }


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def echo_main(task: str) -> int:
    """The floor: answer each complete stamp with a zero command, nothing else."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from std_msgs.msg import Float64MultiArray

    from oil_nodes.nodes.rosmsg import message_class
    from oil_nodes.sim.tasks import config_path
    from oil_nodes.spec import TaskSpec

    spec = TaskSpec.load(config_path(task))
    rclpy.init()
    node = rclpy.create_node("echo")
    pub = node.create_publisher(Float64MultiArray, spec.action.topic,
                                QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
    counts: dict[tuple[int, int], int] = {}
    zeros = [0.0] * spec.action_dim

    def on_msg(msg):
        key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        counts[key] = counts.get(key, 0) + 1
        if counts[key] == len(spec.observation):
            del counts[key]
            pub.publish(Float64MultiArray(data=zeros))

    for src in spec.observation:
        node.create_subscription(message_class(src.type), src.topic, on_msg, qos_profile_sensor_data)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    return 0


def inference_ms(checkpoint, calls: int = 2000) -> float:
    obs = np.full(checkpoint.spec.obs_dim, 0.05)
    times = []
    for _ in range(calls):
        t0 = time.perf_counter_ns()
        checkpoint.act(obs)
        times.append(time.perf_counter_ns() - t0)
    return float(np.median(times)) / 1e6


def measure(task: str, args, work: Path) -> dict:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from oil_nodes import procs
    from oil_nodes.checkpoint import Checkpoint
    from oil_nodes.ingest import ingest
    from oil_nodes.sim.tasks import config_path
    from oil_nodes.train import train

    dataset = work / f"{task}.oilds"
    ingest([REPO / "bags" / f"{task}_mixed_mcap"], config_path(task), dataset)
    checkpoint_path = train(dataset, "bc", work / f"{task}.safetensors", {"steps": 100})["checkpoint"]
    checkpoint = Checkpoint.load(checkpoint_path)
    seconds = 2.0 if args.quick else args.seconds
    sweep_s = 1.0 if args.quick else 10.0
    figures: dict = {"inference_ms": round(inference_ms(checkpoint), 4)}
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("robot", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    robot = Robot(node, checkpoint.spec)

    def wire(proc):
        try:
            robot.answered(executor, proc)
        except RuntimeError as exc:
            raise RuntimeError(f"{task}: {exc} (logs in {work})") from None
        robot.run(executor, RATE_HZ, 0.5)  # warm-up, discarded

    try:
        echo = subprocess.Popen([sys.executable, __file__, "--echo", task], stdout=open(work / f"echo_{task}.log", "w"),
                                stderr=subprocess.STDOUT)
        try:
            wire(echo)
            figures["echo"] = robot.run(executor, RATE_HZ, seconds)
        finally:
            procs.stop(echo)
        server = procs.start("policy_server", {"checkpoint": str(checkpoint_path)}, work / f"policy_server_{task}.log")
        try:
            wire(server)
            figures["policy_server"] = robot.run(executor, RATE_HZ, seconds)
            sweep = {}
            for rate in SWEEP_HZ:
                sweep[rate] = robot.run(executor, rate, sweep_s)
                if sweep[rate]["late_cycles"] or sweep[rate]["dropped"]:
                    break
            figures["sweep"] = sweep
            held = [r for r, f in sweep.items() if not f["late_cycles"] and not f["dropped"]]
            figures["highest_rate_without_late_cycles_hz"] = max(held) if held else 0
            if args.soak_s and task == TASKS[0]:
                figures["soak"] = soak(executor, robot, server.pid, args.soak_s)
        finally:
            procs.stop(server)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    floor, served = figures["echo"]["p50_ms"], figures["policy_server"]["p50_ms"]
    if floor is not None and served is not None:
        figures["p50_over_floor_ms"] = round(served - floor, 4)
        figures["p50_over_floor_and_inference_ms"] = round(served - floor - figures["inference_ms"], 4)
    return figures


def soak(executor, robot, pid: int, seconds: float) -> dict:
    """500 Hz for ``seconds`` in 30 s pieces, sampling the server's resident memory after each."""
    samples = [rss_kib(pid)]
    late = 0
    for _ in range(max(1, int(seconds // 30))):
        late += robot.run(executor, RATE_HZ, 30.0)["late_cycles"]
        samples.append(rss_kib(pid))
    return {"seconds": seconds, "rss_kib_start": samples[0], "rss_kib_end": samples[-1],
            "rss_kib_samples": samples, "late_cycles": late}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 s per measurement (what the tests run)")
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each 500 Hz measurement")
    ap.add_argument("--soak-s", type=float, default=0.0, help="also run a memory soak this long (make bench SOAK=600)")
    ap.add_argument("--echo", metavar="TASK", help=argparse.SUPPRESS)  # the echo node's process
    ap.add_argument("--out", type=Path, default=RESULTS / "policy_latency.json")
    args = ap.parse_args()
    ros_environment()
    if args.echo:
        return echo_main(args.echo)
    work = Path(tempfile.mkdtemp(prefix="oil_policy_latency_"))
    results = {"benchmark": "policy_latency", "quick": args.quick, "rate_hz": RATE_HZ,
               "tasks": {task: measure(task, args, work) for task in TASKS}}
    emit(results, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
