"""collect: record demonstration bags from the simulator, as a robot log would hold them.

    ros2 run oil_nodes collect --task reacher --corpus mixed --out bags/ [--storage mcap sqlite3]

Starts sim_bridge (lock-step) and a demonstrator as separate processes, and
one `record` process per storage format, all on this process's ROS domain;
then drives the corpus plan (oil_nodes.sim.corpora) episode by episode: sets
the demonstrator's level, resets the simulator with the episode's seed and
label, and waits for its END event. The bags hold what the topics carried;
``<task>_<corpus>.json`` beside them is the collector's own log of every
episode (seed, level, label, steps, return, normalized score).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import rclpy
from oil_msgs.msg import EpisodeEvent
from rosbags.rosbag2 import Reader

from oil_nodes import procs
from oil_nodes.atomic import write_json
from oil_nodes.nodes.clients import SimClient, set_parameter
from oil_nodes.nodes.rosmsg import EVENT_QOS
from oil_nodes.nodes.simmsgs import camera_topics
from oil_nodes.sim.corpora import CORPORA, PlannedEpisode, plan
from oil_nodes.sim.demonstrators import has_demonstrators
from oil_nodes.sim.plugins import task_names, task_plugin
from oil_nodes.sim.tasks import BUNDLED, camera_every, config_path, expert_config
from oil_nodes.spec import TaskSpec

STORAGE_SUFFIX = {"mcap": "mcap", "sqlite3": "db3"}


def bag_name(task: str, corpus: str, storage: str) -> str:
    return f"{task}_{corpus}_{STORAGE_SUFFIX[storage]}"


def collect(task: str, episodes: list[PlannedEpisode], out_dir: Path, name: str,
            storages=("mcap", "sqlite3"), log=print, episode_timeout_s: float = 120.0,
            snapshots: Path | None = None, record_topics: dict[str, str] | None = None) -> dict:
    """Record ``episodes`` into bags ``out_dir/<name>_<mcap|db3>``; returns the log.

    No recorder misses a message: the simulator starts an episode, and the
    demonstrator answers, only once their writers have matched every recorder
    (``wait_for_subscribers``); for a reliable reader that is readiness.
    ``snapshots``: where the demonstrator finds ``snapshot:<learner>/<file>`` levels;
    ``record_topics``: {topic: type} to record besides the spec's (a camera's raw twin, say)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    bags = {s: out_dir / f"{name}_{STORAGE_SUFFIX[s]}" for s in storages}
    for path in bags.values():
        if path.exists():
            raise FileExistsError(f"bag {path} exists; remove it first")
    record = _record(task, episodes, bags, name, log, episode_timeout_s, snapshots, record_topics or {})
    manifest = out_dir / f"{name}.json"
    write_json(manifest, record)
    return record


def episode_row(task: str, episode: int, seed: int, level: str, label: str, steps: int, episode_return: float,
                outcome: str) -> dict:
    """One episode of a bag's manifest (``<name>.json``)."""
    return {"episode": int(episode), "seed": int(seed), "level": level, "label": label, "steps": int(steps),
            "return": float(episode_return), "normalized": round(float(task_plugin(task).normalized_score(episode_return)), 3),
            "outcome": outcome}


def _record(task: str, episodes: list[PlannedEpisode], bags: dict[str, Path], name: str, log,
            episode_timeout_s: float, snapshots: Path | None, record_topics: dict[str, str]) -> dict:
    spec = TaskSpec.load(config_path(task))
    # A camera task's demonstrator reads its privileged spec's topics (the target point):
    # the bags hold those too, so the same corpus also trains a state-based policy.
    expert = TaskSpec.load(expert_config(task))
    cameras = {c.topic: c.type for c in getattr(spec, "cameras", ())}
    extra = {**cameras, **{t: ty for t, ty in expert.input_topics().items() if t not in spec.input_topics()},
             **record_topics}
    logs = Path(tempfile.mkdtemp(prefix=f"oil_collect_{name}_"))
    first = episodes[0].level
    n_rec = len(bags)
    # Every recorder reads every topic; the demonstrator also reads the observation and
    # event topics, and this node the events. Counting them per topic, no reader that is
    # not a recorder can stand in for one that has not matched yet.
    # A compressed camera's raw twin (simmsgs.camera_topics) is not recorded: nobody to wait for.
    readers = {**{t: 0 for cam in getattr(spec, "cameras", ()) for t in camera_topics(cam)},
               "/clock": n_rec, spec.reward.topic: n_rec, spec.episodes.topic: n_rec + 2,
               **{t: n_rec for t in extra}, **{src.topic: n_rec + 1 for src in expert.observation}}
    sim = procs.start("sim_bridge", {"task": task, "mode": "lockstep", "wait_for_subscribers": n_rec,
                                     "wait_for_readers": [f"{t}:{n}" for t, n in readers.items()]},
                      logs / "sim_bridge.log")
    demo = procs.start("demonstrator", {"task": task, "level": first, "wait_for_subscribers": 1 + n_rec,
                                        **({"snapshots": str(Path(snapshots).resolve())} if snapshots else {})},
                       logs / "demonstrator.log")
    recorders = [procs.start("record", {"task": task, "output": str(path), "storage": s, "use_sim_time": True,
                              "compression": "zstd" if s == "mcap" else "none",
                              **({"extra_topics": [f"{t}:{ty}" for t, ty in extra.items()]} if extra else {})},
                             logs / f"record_{s}.log") for s, path in bags.items()]
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("collect", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    ends: list[EpisodeEvent] = []
    node.create_subscription(EpisodeEvent, spec.episodes.topic,
                             lambda m: ends.append(m) if m.event == EpisodeEvent.END else None, EVENT_QOS)
    record = {"task": task, "name": name, "bags": {s: p.name for s, p in bags.items()}, "episodes": []}
    try:
        sim_client = SimClient(node, executor)
        sim_client.wait_ready()
        level = first
        for i, ep in enumerate(episodes):
            if ep.level != level:
                set_parameter(node, executor, "/demonstrator", "level", ep.level)
                level = ep.level
            n_before = len(ends)
            started = sim_client.reset(ep.seed, ep.label, f"demonstrator:{ep.level}")
            if not started.success:
                raise RuntimeError(f"episode {i} (seed {ep.seed}): {started.message}; logs in {logs}")
            deadline = time.monotonic() + episode_timeout_s
            while len(ends) == n_before:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"episode {i} (seed {ep.seed}) did not end; logs in {logs}")
                executor.spin_once(timeout_sec=0.05)
            end = ends[-1]
            if end.seed != ep.seed or end.outcome not in ("terminated", "truncated"):
                raise RuntimeError(f"episode {i} (seed {ep.seed}) ended as {end.outcome} (seed {end.seed}); logs in {logs}")
            row = episode_row(task, end.episode, ep.seed, ep.level, ep.label, end.steps, end.episode_return, end.outcome)
            record["episodes"].append(row)
            log(f"  {name}: episode {i + 1}/{len(episodes)} {ep.level:<12} {ep.label:<10} "
                f"{end.steps:5d} steps, return {end.episode_return:9.2f} ({row['normalized']:6.1f})")
        # Let the last messages reach the recorders before they close.
        executor.spin_once(timeout_sec=0.5)
    finally:
        codes = procs.stop(*recorders)
        procs.stop(demo, sim)
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    if any(codes):
        raise RuntimeError(f"a recorder failed (exit codes {codes}); logs in {logs}")
    steps = sum(e["steps"] for e in record["episodes"])
    for path in bags.values():
        if not (path / "metadata.yaml").is_file():
            raise RuntimeError(f"bag {path} was not closed; logs in {logs}")
        # The bag must hold every message the episodes made: a reward per step, two markers
        # per episode, a state per step plus each episode's first, and a command per step
        # at least (the demonstrator also answers each episode's last state; a state the
        # simulator sent again is recorded again, and ingest drops such exact duplicates).
        with Reader(path) as reader:
            counts = {c.topic: c.msgcount for c in reader.connections}
        exact = {spec.reward.topic: steps, spec.episodes.topic: 2 * len(episodes)}
        observed = [t for t in expert.input_topics() if t != "/tf_static"]  # a frame entry's: /tf
        at_least = {spec.action.topic: steps, **{topic: steps + len(episodes) for topic in observed}}
        # A camera renders every k-th step of an episode from its first state on.
        for cam in getattr(spec, "cameras", ()):
            every = camera_every(spec, cam)
            at_least[cam.topic] = sum(e["steps"] // every + 1 for e in record["episodes"])
        missing = {t: f"{counts.get(t, 0)} of {n}" for t, n in exact.items() if counts.get(t, 0) != n}
        missing.update({t: f"{counts.get(t, 0)} of at least {n}" for t, n in at_least.items() if counts.get(t, 0) < n})
        if missing:
            raise RuntimeError(f"bag {path}: messages missing {missing}; logs in {logs}")
    return record


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="collect", description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", action="append", choices=[t for t in task_names() if has_demonstrators(t)],
                        help=f"task(s) with demonstrators; default: {', '.join(BUNDLED)}")
    parser.add_argument("--corpus", action="append", choices=CORPORA, help="corpus kind(s); default: all")
    parser.add_argument("--scale", type=int, default=1, help="episode count multiplier (1: the bundled corpora)")
    parser.add_argument("--out", type=Path, default=Path("bags"))
    parser.add_argument("--storage", nargs="+", default=["mcap", "sqlite3"], choices=sorted(STORAGE_SUFFIX))
    parser.add_argument("--force", action="store_true", help="replace existing bags")
    args = parser.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    # A domain of its own, so that a robot or another run on this machine is not disturbed.
    os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))
    for task in args.task or BUNDLED:
        for corpus in args.corpus or CORPORA:
            name = f"{task}_{corpus}"
            if args.force:
                for s in args.storage:
                    shutil.rmtree(args.out / f"{name}_{STORAGE_SUFFIX[s]}", ignore_errors=True)
            print(f"collecting {name} (scale {args.scale}) into {args.out}/", flush=True)
            try:
                collect(task, plan(task, corpus, args.scale), args.out, name, args.storage)
            except (RuntimeError, TimeoutError, FileExistsError) as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
