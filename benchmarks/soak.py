#!/usr/bin/env python3
"""An hour's soak: sim_bridge in realtime, policy_server closing the loop, a recorder taking it all.

Three processes run as on a robot for ``--minutes`` (60 by default, ``make soak``):
sim_bridge (reacher, realtime at its 50 Hz control rate, a new episode when one
ends), policy_server answering each state with a command, and ``record``
writing the task's topics into a bag. This script listens beside them: a
cycle is a state on /joint_states as it arrives here, its latency the time to
the first command that arrives before the next state (policy_latency's
``cycle_figures``), a cycle with none is late (dropped, if its command never
comes). Every ``--sample-s`` (60 s) it writes a sample: each process's resident
memory (``policy_latency.rss_kib``) and open file descriptors, and the window's
p50 and p99 latency, late and dropped cycles, and the bag's size.

At the end, per process, the resident memory's slope (least squares over the
samples after the first, which is start-up), in percent of its size per hour,
the same over the second half of the run only (the recorder's memory settles
more slowly: its mcap writer also keeps the summary, a chunk index per flush),
and the descriptors' growth; and the drift of p99 latency, the last third of
the windows against the first. Targets (issue 30): memory under 1 %/h, p99
drift under 10 %, no descriptor growth. A short run (CI: 2 minutes, 10 s
samples) sees the slope through more noise: tests/integration/test_soak.py
allows for that.

Writes benchmarks/results/soak.json (printed as one JSON line).

    python benchmarks/soak.py [--minutes 60] [--sample-s 60] [--out PATH]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import RESULTS, emit, ros_environment
from policy_latency import cycle_figures, rss_kib

REPO = Path(__file__).resolve().parents[1]
TASK = "reacher"


def open_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def slope_pct_per_h(t_s: list[float], values: list[float]) -> float:
    """Least-squares slope of ``values`` over ``t_s``, in percent of their mean per hour."""
    if len(t_s) < 2:
        return float("nan")
    slope = np.polyfit(np.asarray(t_s, dtype=float), np.asarray(values, dtype=float), 1)[0]  # per second
    return float(slope * 3600.0 / np.mean(values) * 100.0)


class Listener:
    """States and commands as they arrive here, by arrival time."""

    def __init__(self, node, spec):
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        self.states: list[int] = []
        self.commands: list[int] = []
        node.create_subscription(JointState, "/joint_states", lambda _: self.states.append(time.perf_counter_ns()),
                                 qos_profile_sensor_data)
        node.create_subscription(Float64MultiArray, spec.action.topic,
                                 lambda _: self.commands.append(time.perf_counter_ns()),
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))

    def window(self, period_ns: int) -> dict:
        """The figures of the cycles since the last window (the newest state's command may still
        be on its way: it stays for the next window)."""
        states, self.states = self.states[:-1], self.states[-1:]
        cut = states[-1] + period_ns if states else 0
        commands = [c for c in self.commands if c < cut]
        self.commands = [c for c in self.commands if c >= cut]
        if not states or not commands:
            return {"cycles": len(states), "commands": len(commands), "late_cycles": len(states),
                    "dropped": max(0, len(states) - len(commands)), "p50_ms": None, "p99_ms": None}
        figures = cycle_figures(np.array(states), np.array(sorted(commands)), period_ns, 0)
        figures.pop("driver_overruns")
        return figures


def soak(seconds: float, sample_s: float, work: Path) -> dict:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from oil_nodes import procs
    from oil_nodes.ingest import ingest
    from oil_nodes.sim.tasks import config_path
    from oil_nodes.spec import TaskSpec
    from oil_nodes.train import train

    spec = TaskSpec.load(config_path(TASK))
    period_ns = int(round(spec.period_s * 1e9))
    dataset = work / f"{TASK}.oilds"
    ingest([REPO / "bags" / f"{TASK}_mixed_mcap"], config_path(TASK), dataset)
    checkpoint = train(dataset, "bc", work / f"{TASK}.safetensors", {"steps": 100})["checkpoint"]
    bag = work / "soak_bag"
    running = {
        "sim_bridge": procs.start("sim_bridge", {"task": TASK, "mode": "realtime", "auto_reset": True},
                                  work / "sim_bridge.log"),
        # The bridge's states carry its sim time (/clock): the others run on it, as against a simulator.
        "policy_server": procs.start("policy_server", {"checkpoint": checkpoint, "use_sim_time": True},
                                     work / "policy_server.log"),
        "record": procs.start("record", {"task": TASK, "output": str(bag), "use_sim_time": True}, work / "record.log"),
    }
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("soak", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    listener = Listener(node, spec)
    samples = []
    try:
        deadline = time.monotonic() + 120
        while not listener.commands:  # the loop is closed: a command has come
            if time.monotonic() > deadline or any(p.poll() is not None for p in running.values()):
                raise RuntimeError(f"soak: the loop did not close (logs in {work})")
            executor.spin_once(timeout_sec=0.05)
        t0 = time.monotonic()
        listener.window(period_ns)  # start-up, discarded
        for k in range(int(round(seconds / sample_s)) + 1):  # a sample at 0, then one per sample_s
            next_at = t0 + k * sample_s
            while (wait := next_at - time.monotonic()) > 0:
                executor.spin_once(timeout_sec=min(wait, 0.05))
            dead = [name for name, p in running.items() if p.poll() is not None]
            if dead:
                raise RuntimeError(f"soak: {', '.join(dead)} ended after {time.monotonic() - t0:.0f} s (logs in {work})")
            samples.append({"t_s": round(time.monotonic() - t0, 2),
                            "rss_kib": {name: rss_kib(p.pid) for name, p in running.items()},
                            "fds": {name: open_fds(p.pid) for name, p in running.items()},
                            "bag_bytes": folder_bytes(work / f".{bag.name}.partial"),
                            **({} if k == 0 else listener.window(period_ns))})
            print(f"  soak {samples[-1]['t_s']:.0f} s: rss {samples[-1]['rss_kib']} KiB, "
                  f"p99 {samples[-1].get('p99_ms')} ms", file=sys.stderr, flush=True)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        codes = dict(zip(running, procs.stop(*running.values())))
    return summarize(samples, codes, bag)


def summarize(samples: list[dict], codes: dict, bag: Path) -> dict:
    later = samples[1:]  # the first sample is start-up: allocators and DDS histories filling
    t = [s["t_s"] for s in later]
    names = list(samples[0]["rss_kib"])
    windows = [s for s in later if s.get("p99_ms") is not None]
    third = max(1, len(windows) // 3)
    first_p99 = float(np.median([s["p99_ms"] for s in windows[:third]])) if windows else float("nan")
    last_p99 = float(np.median([s["p99_ms"] for s in windows[-third:]])) if windows else float("nan")
    half = later[len(later) // 2:]

    return {
        "processes": {name: {
            "rss_kib_first": samples[0]["rss_kib"][name], "rss_kib_last": samples[-1]["rss_kib"][name],
            "rss_slope_pct_per_h": round(slope_pct_per_h(t, [s["rss_kib"][name] for s in later]), 3),
            # After a longer warm-up (the recorder's write path settles over a minute or so):
            "rss_slope_second_half_pct_per_h": round(slope_pct_per_h([s["t_s"] for s in half],
                                                                     [s["rss_kib"][name] for s in half]), 3),
            "fds_first": samples[0]["fds"][name], "fds_last": samples[-1]["fds"][name],
            "fds_max_after_first": max(s["fds"][name] for s in later) if later else samples[0]["fds"][name],
            "exit_code": codes[name]} for name in names},
        "cycles": sum(s.get("cycles", 0) for s in later),
        "late_cycles": sum(s.get("late_cycles", 0) for s in later),
        "dropped": sum(s.get("dropped", 0) for s in later),
        "p50_ms_median": round(float(np.median([s["p50_ms"] for s in windows])), 4) if windows else None,
        "p99_ms_first_third": round(first_p99, 4), "p99_ms_last_third": round(last_p99, 4),
        "p99_drift_pct": round((last_p99 - first_p99) / first_p99 * 100.0, 2) if windows else None,
        "bag": str(bag), "bag_bytes": folder_bytes(bag),
        "samples": samples,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="how long (make soak: 60)")
    ap.add_argument("--seconds", type=float, help="how long, in seconds (overrides --minutes)")
    ap.add_argument("--sample-s", type=float, default=60.0, help="seconds between samples")
    ap.add_argument("--out", type=Path, default=RESULTS / "soak.json")
    ap.add_argument("--keep", action="store_true", help="keep the work folder (the bag, the logs)")
    args = ap.parse_args()
    seconds = args.seconds if args.seconds is not None else args.minutes * 60.0
    if seconds < 2 * args.sample_s:
        ap.error(f"a soak of {seconds:g} s needs at least two samples of {args.sample_s:g} s")
    ros_environment()
    work = Path(tempfile.mkdtemp(prefix="oil_soak_"))
    t0 = time.monotonic()
    figures = soak(seconds, args.sample_s, work)
    record = {"benchmark": "soak", "task": TASK, "seconds": seconds, "sample_s": args.sample_s,
              "wall_s": round(time.monotonic() - t0, 1), **figures}
    if not args.keep:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
        record["bag"] = "(removed; --keep keeps it)"
    emit(record, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
