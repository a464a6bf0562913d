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

Camera: the camera task (reacher_camera) with its camera at 128x128, a BC
policy with the image encoder trained briefly on the task's bag (its 84x84
frames ingested at 128x128), served at 30 Hz, as a camera robot runs. Each
cycle the driver publishes a JPEG CompressedImage of a rendered 128x128 frame
(the sim's own picture, encoded once), then the joint states, all with one
stamp; the figure is from publishing the frame to the command: p50, p99, late
and dropped cycles (target: p50 under 10 ms, no drops), against the echo floor
(which answers once the frame and the joints of a stamp are in), and the
policy's in-process inference with a frame (one torch thread, as policy_server
infers by default) and the frame's decode time.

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
CAMERA_TASK, CAMERA_SIZE, CAMERA_RATE_HZ = "reacher_camera", 128, 30.0
_frames: dict = {}  # camera topic -> the CompressedImage fields published every cycle


def camera_frame(spec, cam) -> dict:
    """A JPEG of the camera task's own scene at the camera's size, rendered and encoded once."""
    if cam.topic not in _frames:
        from oil_nodes.camera import compressed_fields
        from oil_nodes.sim.tasks import make_task

        task = make_task(CAMERA_TASK, spec)
        task.reset(0)
        _frames[cam.topic] = compressed_fields(task.render(cam))
        task.close()
    return _frames[cam.topic]


def observation_topics(spec) -> list:
    """(topic, type) in publishing order: the cameras first (a robot's frame of a step is
    out before its joint states), then the vector's topics."""
    return [(c.topic, c.type) for c in spec.cameras] + [(s.topic, s.type) for s in spec.observation]


def observation_messages(spec, stamp_ns: int) -> list:
    """One message per topic of ``observation_topics``, all stamped ``stamp_ns``, small arbitrary values
    (a camera: the task's rendered frame)."""
    from geometry_msgs.msg import PointStamped
    from sensor_msgs.msg import CompressedImage, JointState

    from oil_nodes.nodes.rosmsg import time_msg

    out = []
    for cam in spec.cameras:
        msg = CompressedImage(**camera_frame(spec, cam))
        msg.header.stamp = time_msg(stamp_ns)
        out.append(msg)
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
        self.pubs = [node.create_publisher(message_class(t), topic, qos_profile_sensor_data)
                     for topic, t in observation_topics(spec)]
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


def echo_main(task: str, spec_path: str = "") -> int:
    """The floor: answer each complete stamp with a zero command, nothing else."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from std_msgs.msg import Float64MultiArray

    from oil_nodes.nodes.rosmsg import message_class
    from oil_nodes.sim.tasks import config_path
    from oil_nodes.spec import TaskSpec

    spec = TaskSpec.load(spec_path or config_path(task))
    topics = observation_topics(spec)
    rclpy.init()
    node = rclpy.create_node("echo")
    pub = node.create_publisher(Float64MultiArray, spec.action.topic,
                                QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
    counts: dict[tuple[int, int], int] = {}
    zeros = [0.0] * spec.action_dim

    def on_msg(msg):
        key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        counts[key] = counts.get(key, 0) + 1
        if counts[key] == len(topics):
            del counts[key]
            pub.publish(Float64MultiArray(data=zeros))

    for topic, t in topics:
        node.create_subscription(message_class(t), topic, on_msg, qos_profile_sensor_data)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    return 0


def inference_ms(checkpoint, calls: int = 2000) -> float:
    obs = np.full(checkpoint.spec.obs_dim, 0.05)
    frames = {c.name: np.full(c.shape, 100, dtype=c.dtype) for c in checkpoint.spec.cameras}
    times = []
    for _ in range(calls):
        t0 = time.perf_counter_ns()
        checkpoint.act(obs, frames) if frames else checkpoint.act(obs)
        times.append(time.perf_counter_ns() - t0)
    return float(np.median(times)) / 1e6


def decode_ms(spec, calls: int = 500) -> float:
    """Median of oil_nodes.camera.preprocess on the published frame (what the server does on arrival)."""
    from types import SimpleNamespace

    from oil_nodes.camera import preprocess

    cam = spec.cameras[0]
    msg = SimpleNamespace(**camera_frame(spec, cam))
    times = []
    for _ in range(calls):
        t0 = time.perf_counter_ns()
        preprocess(cam, msg)
        times.append(time.perf_counter_ns() - t0)
    return float(np.median(times)) / 1e6


def camera_spec(work: Path) -> Path:
    """The camera task's spec with its camera at CAMERA_SIZE x CAMERA_SIZE."""
    import yaml

    from oil_nodes.sim.tasks import config_path

    doc = yaml.safe_load(config_path(CAMERA_TASK).read_text())
    for item in doc["observation"]:
        if "image" in item:
            item["image"].update(height=CAMERA_SIZE, width=CAMERA_SIZE, rate_hz=CAMERA_RATE_HZ)
    path = work / f"{CAMERA_TASK}_{CAMERA_SIZE}.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def measure_camera(args, work: Path) -> dict:
    """policy_server at 30 Hz with a 128x128 camera (the module docstring)."""
    import torch

    from oil_nodes.checkpoint import Checkpoint
    from oil_nodes.ingest import ingest
    from oil_nodes.spec import TaskSpec
    from oil_nodes.train import train

    spec_path = camera_spec(work)
    dataset = work / f"{CAMERA_TASK}.oilds"
    ingest([REPO / "bags" / f"{CAMERA_TASK}_mixed_mcap"], spec_path, dataset)
    checkpoint_path = train(dataset, "bc", work / f"{CAMERA_TASK}.safetensors", {"steps": 2, "batch_size": 8})["checkpoint"]
    checkpoint = Checkpoint.load(checkpoint_path)
    spec = TaskSpec.load(spec_path)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as policy_server infers (its inference_threads)
    figures: dict = {"camera": f"{CAMERA_SIZE}x{CAMERA_SIZE} rgb, JPEG CompressedImage",
                     "frame_bytes": len(camera_frame(spec, spec.cameras[0])["data"]),
                     "rate_hz": CAMERA_RATE_HZ, "inference_ms": round(inference_ms(checkpoint, 300), 4),
                     "decode_ms": round(decode_ms(spec), 4), "inference_threads": 1}
    torch.set_num_threads(threads)
    figures.update(echo_then_server(CAMERA_TASK, checkpoint, work, CAMERA_RATE_HZ, 3.0 if args.quick else args.seconds,
                                    ["--echo-spec", str(spec_path)]))
    served = figures["policy_server"]
    figures["target_p50_ms"] = 10.0
    figures["target_met"] = bool(served["p50_ms"] is not None and served["p50_ms"] < 10.0
                                 and served["dropped"] == 0 and served["late_cycles"] == 0)
    return figures


def echo_then_server(task: str, checkpoint, work: Path, rate_hz: float, seconds: float, echo_args=(),
                     with_server=None) -> dict:
    """The driver at ``rate_hz`` for ``seconds`` against the echo floor, then against
    policy_server serving ``checkpoint``: {"echo": figures, "policy_server": figures}, and what
    ``with_server(executor, robot, server process)`` adds while the server still runs."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from oil_nodes import procs

    figures: dict = {}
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
        robot.run(executor, rate_hz, max(0.5, 15 / rate_hz))  # warm-up, discarded

    try:
        echo = subprocess.Popen([sys.executable, __file__, "--echo", task, *echo_args],
                                stdout=open(work / f"echo_{task}.log", "w"), stderr=subprocess.STDOUT)
        try:
            wire(echo)
            figures["echo"] = robot.run(executor, rate_hz, seconds)
        finally:
            procs.stop(echo)
        server = procs.start("policy_server", {"checkpoint": str(checkpoint.path)}, work / f"policy_server_{task}.log")
        try:
            wire(server)
            figures["policy_server"] = robot.run(executor, rate_hz, seconds)
            if with_server is not None:
                figures.update(with_server(executor, robot, server))
        finally:
            procs.stop(server)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    return figures


def measure(task: str, args, work: Path) -> dict:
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

    def sweep_and_soak(executor, robot, server) -> dict:
        out: dict = {}
        sweep = {}
        for rate in SWEEP_HZ:
            sweep[rate] = robot.run(executor, rate, sweep_s)
            if sweep[rate]["late_cycles"] or sweep[rate]["dropped"]:
                break
        out["sweep"] = sweep
        held = [r for r, f in sweep.items() if not f["late_cycles"] and not f["dropped"]]
        out["highest_rate_without_late_cycles_hz"] = max(held) if held else 0
        if args.soak_s and task == TASKS[0]:
            out["soak"] = soak(executor, robot, server.pid, args.soak_s)
        return out

    figures.update(echo_then_server(task, checkpoint, work, RATE_HZ, seconds, with_server=sweep_and_soak))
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
    ap.add_argument("--echo-spec", default="", help=argparse.SUPPRESS)
    ap.add_argument("--camera-only", action="store_true", help="only the camera measurement")
    ap.add_argument("--out", type=Path, default=RESULTS / "policy_latency.json")
    args = ap.parse_args()
    ros_environment()
    if args.echo:
        return echo_main(args.echo, args.echo_spec)
    work = Path(tempfile.mkdtemp(prefix="oil_policy_latency_"))
    results = {"benchmark": "policy_latency", "quick": args.quick, "rate_hz": RATE_HZ,
               "tasks": {} if args.camera_only else {task: measure(task, args, work) for task in TASKS},
               "camera": measure_camera(args, work)}
    emit(results, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
