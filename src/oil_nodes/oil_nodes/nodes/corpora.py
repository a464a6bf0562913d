"""corpora: the locomotion tasks' paper-scale corpora, as rosbag2 bags, from the committed learner snapshots.

    ros2 run oil_nodes corpora [--task hopper ...] [--corpus final ...] [--out out/corpora] [--jobs 2]

Which corpora, and what each holds: ``oil_nodes.sim.paper_corpora``. Each is
written to ``<out>/<task>_<corpus>_mcap`` with a manifest ``<task>_<corpus>.json``
(every episode's seed, level, label, steps, return), then ingested through the
task's spec into ``<task>_<corpus>.oilds``. Run from the repository (the
defaults of --snapshots, --scores and --results are its files).
``--results`` (``benchmarks/results/corpora.json``) gets, per
corpus: transitions, episodes, labelled expert episodes, behaviour returns
(mean, best 1 %), the dataset's sha256 and the time taken.

Why not `collect`: a million steps through DDS in lock-step take hours. This
writes the bags directly from in-process rollouts, and writes what `collect`
would have recorded: the messages `sim_bridge` publishes (``simmsgs``, the
same code), the command the `demonstrator` node answers each state with, the
same stamps (``sim.bridge.BridgeSession``'s clock: a sim_bridge started for
this bag), log times as `record` gives them in sim time (a message's header
stamp; a command the stamp of the state it answers; a reward the stamp of the
step that earned it), the same topics and type definitions (``record``'s
writer). ``tests/integration/test_corpora.py`` writes a small corpus both
ways and ingests both to identical arrays.

A run that was killed (or stopped) is resumed by running it again with the
same arguments: a corpus whose manifest is there (written after its bag is
closed) is not written again, and one whose dataset is there (written whole
or not at all) is not ingested again; what a killed run left half-done is
removed and redone. ``--force`` redoes everything.

One rollout serves every bag that holds its episode: corpora share their
pools' first episodes (say the 1000 random ones), so each episode is rolled
out once and its messages written to each of its bags with that bag's clock
and labels.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from oil_msgs.msg import EpisodeEvent
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

from oil_nodes.atomic import write_json
from oil_nodes.bagio import BagWriter, typestore_with
from oil_nodes.compute import CLUSTER_HELP, ComputeError, connect
from oil_nodes.nodes.collect import episode_row
from oil_nodes.nodes.record import oil_msg_files, spec_topics
from oil_nodes.nodes.simmsgs import event_message, state_messages
from oil_nodes.sim.bridge import BridgeSession, EpisodeEnd, EpisodeStart
from oil_nodes.sim.corpora import PlannedEpisode
from oil_nodes.sim.paper_corpora import (
    CORPORA,
    LEARNER,
    OTHER_EPISODES,
    POOLS,
    TRANSITIONS,
    LevelActors,
    Pools,
    compare_histories,
    compositions,
    real_history,
)
from oil_nodes.sim.tasks import make_task


@dataclass
class RolledEpisode:
    """One episode's messages (events apart), stamps relative to its START."""

    planned: PlannedEpisode
    messages: list = field(default_factory=list)  # (topic, stamp relative to START, cdr, has a header)
    end: EpisodeEnd | None = None
    start_ns: int = 0


def restamp(cdr: bytes, stamp_ns: int) -> bytes:
    """Set the header stamp of a little-endian CDR message whose first field is
    std_msgs/Header (bytes 4..12: int32 sec, uint32 nanosec)."""
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return cdr[:4] + struct.pack("<iI", sec, nanosec) + cdr[12:]


class Roller:
    """Rolls planned episodes out in-process as `sim_bridge` and the `demonstrator` would run them."""

    def __init__(self, task, snapshots: Path):
        self.task = task
        self.session = BridgeSession(task)
        self.reward_topic = task.spec.reward.topic if task.spec.reward else "/reward"
        self.action_topic = task.spec.action.topic
        self.actors = LevelActors(task, snapshots)

    def roll(self, ep: PlannedEpisode) -> RolledEpisode:
        task, session = self.task, self.session
        actor = self.actors(ep.level)
        out = RolledEpisode(ep)
        actor.reset(ep.seed)  # the demonstrator reseeds on START
        out.start_ns = session.reset(ep.seed, ep.label, f"demonstrator:{ep.level}").stamp_ns

        def state(reward=None):
            rel = session.stamp_ns - out.start_ns
            for topic, msg in state_messages(task, session.stamp_ns, reward, self.reward_topic, with_clock=False):
                raw = msg if isinstance(msg, bytes) else serialize_message(msg)  # /tf comes serialized
                out.messages.append((topic, rel, raw, topic != self.reward_topic))

        def command():
            action = actor.act(task.observation())
            msg = task.spec.action_message(action, Float64MultiArray)
            out.messages.append((self.action_topic, session.stamp_ns - out.start_ns, serialize_message(msg), False))
            return action

        state()
        while out.end is None:
            reward, out.end = session.step(command())
            state(reward)
        command()  # the demonstrator answers the last state too; it is recorded
        return out


class BagOut:
    """One bag being written: its own sim clock (a sim_bridge that ran only its
    episodes), its episode count and its manifest rows."""

    def __init__(self, path: Path, task, storage: str = "mcap", compression: str = "zstd"):
        self.path, self.task = path, task
        self.bag = BagWriter(path, storage, typestore_with(oil_msg_files()), compression)
        for topic, msgtype in spec_topics(task.spec).items():
            self.bag.add_topic(topic, msgtype)
        self.bag.open()
        self.event_topic = task.spec.episodes.topic or "/episode"
        self.clock_ns = 0  # physics time plus one period per reset, as BridgeSession.stamp_ns
        self.period_ns = int(round(task.dt * 1e9))
        self.rows: list[dict] = []

    def add(self, rolled: RolledEpisode, label: str) -> None:
        ep, end = rolled.planned, rolled.end
        start_ns = self.clock_ns + self.period_ns
        start = EpisodeStart(len(self.rows), ep.seed, label, f"demonstrator:{ep.level}", start_ns)
        self._event(EpisodeEvent.START, start)
        *steps, last_command = rolled.messages
        for topic, rel, cdr, stamped in steps:
            self.bag.write(topic, start_ns + rel, restamp(cdr, start_ns + rel) if stamped else cdr)
        end_ns = start_ns + (end.stamp_ns - rolled.start_ns)
        self._event(EpisodeEvent.END, replace(end, episode=start.episode, label=label, source=start.source,
                                             stamp_ns=end_ns))
        self.bag.write(last_command[0], end_ns, last_command[2])
        self.clock_ns = end_ns
        self.rows.append(episode_row(self.task.name, start.episode, ep.seed, ep.level, label, end.steps,
                                     end.episode_return, end.outcome))

    def _event(self, kind: int, ep) -> None:
        self.bag.write(self.event_topic, ep.stamp_ns, serialize_message(event_message(kind, ep, self.task.spec.task)))

    def close(self, name: str, made_with: dict | None = None) -> dict:
        self.bag.close()
        manifest = {"task": self.task.name, "name": name, "bags": {self.bag.storage: self.path.name},
                    "writer": "corpora (direct)", **({"made_with": made_with} if made_with else {}),
                    "episodes": self.rows}
        write_json(self.path.parent / f"{name}.json", manifest)
        return manifest


def write_bag(task_name: str, episodes: list[PlannedEpisode], out_dir: Path, name: str, snapshots: Path,
              storage: str = "mcap", compression: str = "zstd") -> dict:
    """Write ``episodes`` (each with its own label) into ``out_dir/<name>_<mcap|db3>``,
    as `collect` would record them; returns the manifest."""
    task = make_task(task_name)
    out_dir.mkdir(parents=True, exist_ok=True)
    bag = BagOut(out_dir / f"{name}_{'db3' if storage == 'sqlite3' else 'mcap'}", task, storage, compression)
    try:
        roller = Roller(task, snapshots)
        for ep in episodes:
            bag.add(roller.roll(ep), ep.label)
    except BaseException:
        bag.bag.abort()
        raise
    return bag.close(name)


def _roller(task_name: str, snapshots: Path) -> Roller:
    return Roller(make_task(task_name), snapshots)


def _roll(roller: Roller, ep: PlannedEpisode) -> RolledEpisode:
    return roller.roll(ep)


class Rollouts:
    """A pool's episodes in order, rolled out here one by one, or with a cluster backend
    (``oil_nodes.compute``) ``chunk`` at a time on simulator actors. An episode's messages depend
    on its seed and level only (stamps are relative to its START), so a chunk rolled anywhere
    gives the bytes a rollout here gives; at most ``chunk - 1`` episodes past a pool's need are
    rolled for nothing."""

    def __init__(self, task_name: str, snapshots: Path, pools: Pools, backend=None, chunk: int = 64):
        self.task_name, self.snapshots, self.pools, self.backend, self.chunk = task_name, snapshots, pools, backend, chunk
        self.roller = Roller(make_task(task_name), snapshots) if backend is None else None
        self.buffer: dict[tuple[str, int], RolledEpisode] = {}

    def get(self, pool: str, i: int) -> RolledEpisode:
        if self.backend is None:
            return self.roller.roll(self.pools.episode(pool, i))
        if (pool, i) not in self.buffer:
            self.buffer.clear()
            size = self.pools.size(pool)
            stop = i + self.chunk if size is None else min(size, i + self.chunk)
            planned = [self.pools.episode(pool, k) for k in range(i, stop)]
            rolled = self.backend.map_with(_roller, (self.task_name, self.snapshots), _roll, planned)
            self.buffer = {(pool, k): r for k, r in zip(range(i, stop), rolled)}
        return self.buffer.pop((pool, i))


def write_task_corpora(task_name: str, names: list[str], out_dir: Path, snapshots: Path, pools: Pools,
                       transitions: int = TRANSITIONS, log=print, other_episodes: int = OTHER_EPISODES,
                       backend=None) -> dict[str, dict]:
    """Every corpus in ``names`` of one task, in one pass over ``pools``; returns
    {corpus: manifest}. ``backend`` (a Ray one, ``oil_nodes.compute``) rolls the episodes out
    there, a chunk at a time; the bags are written here, the same bytes."""
    t0 = last_log = time.monotonic()
    task = make_task(task_name)
    takes = {n: compositions(transitions, other_episodes)[n] for n in names}
    out_dir.mkdir(parents=True, exist_ok=True)
    for n in names:
        for old in (out_dir / f"{task_name}_{n}_mcap", out_dir / f"{task_name}_{n}.oilds"):
            if old.exists():
                raise FileExistsError(f"{old} exists; remove it first (or pass --force)")
    bags = {n: BagOut(out_dir / f"{task_name}_{n}_mcap", task) for n in names}
    rollouts = Rollouts(task_name, snapshots, pools, backend)
    try:
        for pool in POOLS:
            users = [(n, t) for n in names for t in takes[n] if t.pool == pool]
            if not users:
                continue
            taken = {n: [0, 0] for n, _ in users}  # episodes, transitions
            i = 0
            while True:
                wanting = [(n, t) for n, t in users if t.wants(*taken[n], pools.size(pool))]
                if not wanting:
                    break
                rolled = rollouts.get(pool, i)
                for n, t in wanting:
                    bags[n].add(rolled, "expert" if taken[n][0] < t.labelled else "unlabelled")
                    taken[n][0] += 1
                    taken[n][1] += rolled.end.steps
                i += 1
                if time.monotonic() - last_log > 30:
                    last_log = time.monotonic()
                    log(f"  {task_name}: {pool} pool, {i} episodes ({last_log - t0:.0f} s)")
            log(f"  {task_name}: {pool} pool done, {i} episodes ({time.monotonic() - t0:.0f} s)")
    except BaseException:
        for bag in bags.values():
            bag.bag.abort()
        raise
    made_with = {"transitions": transitions, "other_episodes": other_episodes}
    return {n: bags[n].close(f"{task_name}_{n}", made_with) for n in names}


def _level_kind(level: str) -> str:
    """A level as summarised: a recorded history's episodes (one level each) as one."""
    return level.rpartition("/")[0] + "/*" if level.startswith("recorded:") else level


def summarize(manifest: dict, dataset) -> dict:
    """The corpora.json row of one corpus."""
    returns = np.array([e["return"] for e in manifest["episodes"]], dtype=np.float64)
    top = np.sort(returns)[::-1][: max(1, int(np.ceil(0.01 * returns.size)))]
    return {
        "transitions": int(dataset.meta["transitions"]),
        "episodes": len(manifest["episodes"]),
        "labelled_expert_episodes": sum(e["label"] == "expert" for e in manifest["episodes"]),
        "levels": sorted({_level_kind(e["level"]) for e in manifest["episodes"]}),
        "behaviour_return": {"mean": round(float(returns.mean()), 2), "best_1pct_mean": round(float(top.mean()), 2),
                             "min": round(float(returns.min()), 2), "max": round(float(returns.max()), 2)},
        "behaviour_normalized_mean": round(float(np.mean([e["normalized"] for e in manifest["episodes"]])), 2),
        "dataset_sha256": dataset.sha256,
    }


def replayed_exactly(pools: Pools, manifest: dict, pool: str = "recorded") -> bool:
    """Every episode of a bag of the recorded history (``final``; ``medium_replay``, its first
    episodes) has the return the recording learner saw (a replay that drifted, say on another
    MuJoCo version, is refused rather than passed off as the history)."""
    from oil_nodes.sim.learning_history import read_history

    recorded = [e.episode_return for e in read_history(pools.snapshots / pools.history_learner)][:pools.size(pool)]
    written = [e["return"] for e in manifest["episodes"]]
    drifted = [i for i, (a, b) in enumerate(zip(recorded, written)) if not np.isclose(a, b, rtol=1e-9, atol=1e-6)]
    if drifted or len(recorded) != len(written):
        raise ValueError(f"{manifest['name']}: the replay of {pools.history_learner}'s history drifted from it "
                         f"(episodes {drifted[:5]}{'...' if len(drifted) > 5 else ''} of {len(recorded)}, "
                         f"{len(written)} written): the MuJoCo or task version differs from the learner's?")
    return True


def resume_state(task_name: str, names: list[str], out_dir: Path, made_with: dict, force: bool) -> dict[str, str]:
    """Each corpus's state on disk: "done" (bag, manifest, dataset), "ingest" (bag and manifest)
    or "write"; what a killed run left of a corpus to write again is removed here."""
    import shutil

    from oil_nodes.dataset import recover_interrupted_write

    states = {}
    for n in names:
        bag, manifest, dataset = (out_dir / f"{task_name}_{n}_mcap", out_dir / f"{task_name}_{n}.json",
                                  out_dir / f"{task_name}_{n}.oilds")
        recover_interrupted_write(dataset)
        finished = manifest.is_file() and bag.is_dir() and not force
        if finished:
            try:
                made = json.loads(manifest.read_text()).get("made_with")
            except ValueError:
                made = None  # (written atomically: only a hand-edited one is unreadable)
            if made != made_with:
                raise FileExistsError(f"{manifest} was made with {made}, this run asks for {made_with}; "
                                      f"remove it first (or pass --force)")
            states[n] = "done" if dataset.is_dir() else "ingest"
            continue
        for old in (bag, dataset):
            shutil.rmtree(old, ignore_errors=True)
        manifest.unlink(missing_ok=True)
        states[n] = "write"
    return states


def make_task_corpora(task_name: str, names: list[str], out_dir: Path, snapshots: Path, scores: dict,
                      transitions: int, force: bool, other_episodes: int = OTHER_EPISODES, backend=None) -> dict:
    """Write, ingest and summarise one task's corpora (one worker process; with a Ray ``backend``
    in this process, the rollouts there), skipping what an earlier run of the same arguments finished."""
    from oil_nodes.dataset import Dataset
    from oil_nodes.ingest import ingest
    from oil_nodes.sim.tasks import config_path

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    t0 = time.monotonic()
    say = lambda line: print(line, flush=True)  # noqa: E731
    states = resume_state(task_name, names, out_dir, {"transitions": transitions, "other_episodes": other_episodes},
                          force)
    for n, state in states.items():
        if state != "write":
            say(f"  {task_name}_{n}: " + ("written before; ingesting it" if state == "ingest"
                                          else "written and ingested before: skipped"))
    pools = Pools(task_name, snapshots, scores)
    to_write = [n for n in names if states[n] == "write"]
    manifests = write_task_corpora(task_name, to_write, out_dir, snapshots, pools, transitions, say,
                                   other_episodes, backend) if to_write else {}
    for n in names:
        if n not in manifests:
            manifests[n] = json.loads((out_dir / f"{task_name}_{n}.json").read_text())
    manifests = {n: manifests[n] for n in names}
    written_s = time.monotonic() - t0
    rows = {}
    for n, manifest in manifests.items():
        dataset_path = out_dir / f"{task_name}_{n}.oilds"
        if states[n] != "done":
            ingest([out_dir / manifest["bags"]["mcap"]], config_path(task_name), dataset_path)
        rows[n] = summarize(manifest, Dataset.load(dataset_path))
        say(f"  {task_name}_{n}: {rows[n]['transitions']} transitions, {rows[n]['episodes']} episodes, "
            f"mean return {rows[n]['behaviour_return']['mean']}")
    if "final_snapshots" in manifests:  # how close the regenerated history is to the learner's own
        regenerated = [e["return"] for e in manifests["final_snapshots"]["episodes"]]
        rows["final_snapshots"]["history_comparison"] = compare_histories(real_history(pools.log)[:len(regenerated)],
                                                                         regenerated)
    for n, pool in (("final", "recorded"), ("medium_replay", "medium_replay")):
        if n in manifests:  # the recorded history, replayed: each return is the learner's own, exactly
            rows[n]["learner"] = pools.history_learner
            rows[n]["replayed_exactly"] = replayed_exactly(pools, manifests[n], pool)
    return {"task": task_name, "learner": LEARNER[task_name], "snapshots_used": pools.chosen,
            "write_s": round(written_s, 1), "total_s": round(time.monotonic() - t0, 1), "corpora": rows,
            "resumed": [n for n in names if states[n] != "write"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="corpora", description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", action="append", choices=sorted(LEARNER), help="task(s); default: all four")
    parser.add_argument("--corpus", action="append", choices=CORPORA, help="corpus (or corpora); default: all")
    parser.add_argument("--out", type=Path, default=Path("out/corpora"))
    parser.add_argument("--snapshots", type=Path, default=Path("learners"), help="the committed learner snapshots")
    parser.add_argument("--scores", type=Path, default=Path("benchmarks/results/learners.json"),
                        help="the learners' evaluation (which snapshot is the expert)")
    parser.add_argument("--results", type=Path, default=Path("benchmarks/results/corpora.json"),
                        help="corpora.json to update (per task)")
    parser.add_argument("--transitions", type=int, default=TRANSITIONS,
                        help="transitions per pool of the D4RL-manner corpora (random, medium, medium_expert)")
    parser.add_argument("--other-episodes", type=int, default=OTHER_EPISODES,
                        help="random or medium episodes in each corpus's D_o (the papers' 1000; fewer for a quick run)")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="tasks written in parallel")
    parser.add_argument("--force", action="store_true",
                        help="replace existing corpora (without: finished ones are kept, a cut run resumed)")
    parser.add_argument("--cluster", help="rollouts in chunks of episodes on a Ray cluster's simulator actors, the "
                                          "bags written here; " + CLUSTER_HELP)
    args = parser.parse_args(argv)
    tasks, names = args.task or list(LEARNER), args.corpus or list(CORPORA)
    try:
        scores_doc = json.loads(args.scores.read_text())
        scores = {t: scores_doc[LEARNER[t]] for t in tasks}
    except (OSError, ValueError, KeyError) as exc:
        print(f"error: learner scores {args.scores}: {exc!r} (run benchmarks/learners.py --evaluate)", file=sys.stderr)
        return 1
    per_task = {t: names for t in tasks}
    if not args.corpus:  # all of them: those of the recorded history only where it is there and long enough
        for t in tasks:
            try:
                Pools(t, args.snapshots, scores[t]).size("medium_replay")
            except FileNotFoundError as exc:
                per_task[t] = [n for n in names if n not in ("final", "medium_replay")]
                print(f"{t}: no `final` or `medium_replay`: {exc}", flush=True)
            except ValueError as exc:
                per_task[t] = [n for n in names if n != "medium_replay"]
                print(f"{t}: no `medium_replay`: {exc}", flush=True)
    t0 = time.monotonic()
    print(f"corpora {', '.join(names)} of {', '.join(tasks)} into {args.out}/ ({args.jobs} job(s))", flush=True)
    try:
        with connect(args.cluster, max(1, args.jobs), inline=False) as backend:
            if backend.name == "local":  # a task per worker process, as before
                futures = {t: backend.submit(make_task_corpora, t, per_task[t], args.out, args.snapshots, scores[t],
                                             args.transitions, args.force, args.other_episodes) for t in tasks}
                results = {t: backend.result(f) for t, f in futures.items()}
            else:  # the tasks one after another here, each one's rollouts spread over the cluster
                results = {t: make_task_corpora(t, per_task[t], args.out, args.snapshots, scores[t], args.transitions,
                                                args.force, args.other_episodes, backend) for t in tasks}
    except (FileExistsError, FileNotFoundError, ValueError, ComputeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    doc = json.loads(args.results.read_text()) if args.results.exists() else {"benchmark": "corpora", "tasks": {}}
    for t, r in results.items():
        r["transitions_per_pool"] = args.transitions
        if args.other_episodes != OTHER_EPISODES:
            r["other_episodes"] = args.other_episodes
        resumed = r.pop("resumed")
        if set(per_task[t]) != set(CORPORA) or resumed:  # a task's times: all its corpora in one run; a part's: last_run
            del r["write_s"], r["total_s"]
        doc["tasks"].setdefault(t, {"corpora": {}})
        doc["tasks"][t]["corpora"].update(r.pop("corpora"))
        doc["tasks"][t].update(r)
    doc["last_run"] = {"tasks": tasks, "corpora": names, "wall_s": round(time.monotonic() - t0, 1), "jobs": args.jobs}
    args.results.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.results, doc)
    print(json.dumps({"benchmark": "corpora", **doc["last_run"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
