#!/usr/bin/env python3
"""Lock-step closed-loop speed over ROS against the same task stepped in-process.

sim_bridge (lock-step) and the expert demonstrator run as separate processes;
the evaluate action runs N seeded episodes; control steps per second of wall
time are compared with the same demonstrator stepping the same task
in-process, in the same run (this machine is shared and noisy: the ratio is
the figure). Also the rate realtime mode holds (states per second of wall
time against the spec's rate; no command comes, so zeros are held).

Rendering (the camera task, reacher_camera): frames per second at 84x84 and
128x128 RGB, (a) in-process, a control step plus a frame (SimTask.render:
the renderer reused, the worker thread, the lean scene), against the control
step alone in the same run; (b) in sim_bridge over ROS: lock-step with the
expert, a camera rendered and published as sensor_msgs/Image every control
step (rate_hz = the control rate), frames received per second of wall time
by a subscriber in this process, against the same loop without a camera.
MUJOCO_GL is reported (scripts/env.sh: egl). Writes benchmarks/results/sim.json
and prints it as one JSON line.

    python benchmarks/sim_bench.py [--quick] [--out PATH]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from common import RESULTS as RESULTS_DIR, emit, ros_environment
from oil_nodes import procs
from oil_nodes.nodes.clients import SimClient, client_node
from oil_nodes.sim.demonstrators import make_demonstrator
from oil_nodes.sim.evaluate import evaluate
from oil_nodes.sim.tasks import BUNDLED, TASKS, config_path, make_task

RESULTS = RESULTS_DIR / "sim.json"


def over_ros(task: str, episodes: int, logs: Path, command_timeout_s: float = 0.0) -> tuple[float, int]:
    """Lock-step control steps per second of wall time (``command_timeout_s`` > 0: the evaluation's own,
    for a loaded machine)."""
    sim = procs.start("sim_bridge", {"task": task, "mode": "lockstep"}, logs / f"{task}_sim.log")
    demo = procs.start("demonstrator", {"task": task, "level": "expert"}, logs / f"{task}_demo.log")
    try:
        with client_node("sim_bench") as (node, executor):
            client = SimClient(node, executor)
            client.wait_ready()
            client.evaluate(1, first_seed=999, command_timeout_s=command_timeout_s)  # warm-up: discovery, first allocations
            t0 = time.perf_counter()
            res = client.evaluate(episodes, first_seed=0, command_timeout_s=command_timeout_s)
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


CAMERA_TASK = "reacher_camera"
RENDER_SIZES = (84, 128)


def camera_spec(size: int, out: Path) -> Path:
    """The camera task's spec with its camera raw, size x size, rendered every control step."""
    doc = yaml.safe_load(config_path(CAMERA_TASK).read_text())
    for item in doc["observation"]:
        if "image" in item:
            item["image"].update(topic="/camera/top/image_raw", type="sensor_msgs/msg/Image", height=size,
                                 width=size, rate_hz=doc["rate_hz"])
    path = out / f"{CAMERA_TASK}_{size}.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def render_in_process(size: int, seconds: float, logs: Path) -> dict:
    """Control steps with a frame each against control steps alone, per second."""
    task = make_task(CAMERA_TASK, camera_spec(size, logs))
    cam = task.cameras[0]
    zero = np.zeros(task.spec.action_dim)

    def rate(with_frame: bool) -> float:
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            if task.done:
                task.reset(n)
            task.step(zero)
            if with_frame:
                task.render(cam)
            n += 1
        return n / (time.perf_counter() - t0)

    task.reset(0)
    task.render(cam)  # the GL context and buffers
    steps_only, with_frames = rate(False), rate(True)
    task.close()
    frame_ms = 1e3 * (1 / with_frames - 1 / steps_only)
    return {"steps_with_frame_per_s": round(with_frames, 1), "steps_only_per_s": round(steps_only, 1),
            "frame_ms": round(frame_ms, 3)}


def render_over_ros(size: int | None, episodes: int, logs: Path) -> float:
    """Lock-step sim_bridge with the expert: frames (size x size, every step) received per
    second of wall time; ``size`` None: the same loop without a camera, steps per second."""
    from sensor_msgs.msg import Image

    params = {"task": CAMERA_TASK, "mode": "lockstep"}
    if size is not None:
        params["spec"] = str(camera_spec(size, logs))
    name = f"render_{size or 'none'}"
    sim = procs.start("sim_bridge", params, logs / f"{name}_sim.log")
    demo = procs.start("demonstrator", {"task": CAMERA_TASK, "level": "expert"}, logs / f"{name}_demo.log")
    frames: list[float] = []
    try:
        with client_node("sim_bench_render") as (node, executor):
            node.create_subscription(Image, "/camera/top/image_raw", lambda _: frames.append(time.perf_counter()), 1000)
            client = SimClient(node, executor)
            client.wait_ready()
            client.evaluate(1, first_seed=999)  # warm-up: discovery, the GL context
            frames.clear()
            t0 = time.perf_counter()
            res = client.evaluate(episodes, first_seed=0)
            wall = time.perf_counter() - t0
            end = time.perf_counter() + 1.0
            while time.perf_counter() < end:  # the last frames in flight
                executor.spin_once(timeout_sec=0.05)
    finally:
        procs.stop(demo, sim)
    if not res.success:
        raise RuntimeError(f"{CAMERA_TASK}: {res.message}")
    steps = int(sum(res.result.lengths)) + episodes  # a frame per step and each episode's first state
    if size is None:
        return steps / wall
    if len(frames) < steps:
        raise RuntimeError(f"{CAMERA_TASK} {size}x{size}: {len(frames)} frames received of {steps} rendered")
    return len(frames) / wall


def rendering(quick: bool, logs: Path) -> dict:
    seconds, episodes = (1.0, 4) if quick else (5.0, 40)
    out: dict = {"task": CAMERA_TASK, "mujoco_gl": os.environ.get("MUJOCO_GL", ""), "episodes": episodes}
    out["ros_lockstep_no_camera_steps_per_s"] = round(render_over_ros(None, episodes, logs), 1)
    for size in RENDER_SIZES:
        row = render_in_process(size, seconds, logs)
        row["sim_bridge_frames_per_s"] = round(render_over_ros(size, episodes, logs), 1)
        out[f"{size}x{size}"] = row
    out["target_84x84_frames_per_s"] = 200
    out["target_met"] = out["84x84"]["sim_bridge_frames_per_s"] >= 200
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few episodes (what the tests run)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    ros_environment()
    episodes = {"reacher": 4 if args.quick else 40, "inverted_double_pendulum": 1 if args.quick else 5}
    logs = Path(tempfile.mkdtemp(prefix="oil_sim_bench_"))
    results = {}
    for task in (t for t in BUNDLED if not TASKS[t].cameras):  # locomotion: no analytic demonstrators
        ros_rate, ros_steps = over_ros(task, episodes[task], logs)
        local_rate, local_steps = in_process(task, episodes[task])
        spec_rate = make_task(task).spec.rate_hz
        held = realtime_rate(task, 2.0 if args.quick else 10.0, logs)
        results[task] = {"episodes": episodes[task], "steps": ros_steps,
                         "ros_lockstep_steps_per_s": round(ros_rate, 1),
                         "in_process_steps_per_s": round(local_rate, 1),
                         "ros_over_in_process": round(ros_rate / local_rate, 4),
                         "realtime_hz": round(held, 2), "realtime_over_spec_rate": round(held / spec_rate, 4)}
    emit({"benchmark": "sim", "quick": args.quick, "tasks": results, "rendering": rendering(args.quick, logs)},
         args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
