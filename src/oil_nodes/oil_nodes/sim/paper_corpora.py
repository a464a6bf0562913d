"""Paper-scale corpora of the locomotion tasks, regenerated from the committed
learner snapshots (``learners/<learner>/``, see ``oil_nodes.snapshots``).

Every corpus is drawn from five seeded pools of episodes per task:

* ``recorded``: the learning history as the learner ran it: every episode of
  the task's recording learner (``learners/<task>_history/history/``, see
  ``oil_nodes.sim.learning_history``), replayed from its seed and actions, in
  training order;
* ``history``: the learning history regenerated from a learner that kept only
  snapshots and returns: each committed snapshot is rolled out in training
  order, with its stochastic actions, once per episode the learner finished
  between that snapshot and the next (``log.json`` lists those under the
  next one). ``compare_histories`` says how close this is to the real history.
* ``expert``: the expert snapshot (the best on the selection seeds, in
  ``benchmarks/results/learners.json``), stochastic actions;
* ``medium``: the snapshot after the untrained one and before the expert
  whose return is nearest a third of the expert's held-out return,
  stochastic actions;
* ``random``: uniform random actions in the actuator box;
* ``medium_replay``: the recorded history's first episodes, up to the first at
  which the mean return of the last ``REPLAY_WINDOW`` reaches the medium
  snapshot's held-out return (``medium_replay_length``).

Episode i of a pool always has seed ``SEED_BASE[pool] + i`` (the recorded
pool: the seed the learner reset it with, ``learning_history.SEED0 + i``;
all apart from the evaluation seeds, 0..999 and 1000..1019), and its action
noise depends on that seed only, so a pool is the same sequence of episodes every time, and
corpora that share a pool share its first episodes.

A corpus takes the first episodes of one or more pools (``Take``):

* ``final`` (COIL's setting: "all the training experience of an SAC agent
  from scratch"): the whole recorded history, unlabelled;
* ``final_snapshots``: the whole regenerated history, unlabelled (what
  ``final`` was before the learners recorded theirs; COIL is run on both);
* ``expert_random_K`` for K in 1, 4, 7 (DWBC's Setting 1): the first 10 expert
  episodes, of which the first K are labelled expert (D_e) and the other 10 - K
  unlabelled, and 1000 random episodes, unlabelled (D_o);
* ``expert_medium_K``: the same with 1000 medium episodes in place of random;
* ``random``, ``medium``, ``medium_expert`` in the manner of D4RL: episodes of
  the pool until ``transitions`` (default 200k; D4RL has 1M) transitions, and
  for ``medium_expert`` that many of medium and of expert. Random and medium
  hold at least the 1000 episodes the DWBC corpora use, so they contain them;
* ``medium_replay``, shaped as D4RL's (the replay buffer of an SAC run stopped
  once it reached the medium level): the whole ``medium_replay`` pool, unlabelled.

Levels (what acts in an episode), shared with the ``demonstrator`` node so a
corpus recorded over DDS acts the same: ``snapshot:<learner>/<file>`` (a
snapshot's sampled actions), a bundled task's demonstrator level, or for the
other tasks ``random`` (uniform in the actuator box); and
``recorded:<learner>/<i>``, episode i of a recorded history, action for action.

This module does not import rclpy.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from oil_nodes.sim.corpora import PlannedEpisode
from oil_nodes.sim.evaluate import EpisodeResult, random_policy, run_episode

LEARNER = {"hopper": "hopper_sac", "walker2d": "walker2d_sac", "halfcheetah": "halfcheetah_sac", "ant": "ant"}
HISTORY_LEARNER = {task: f"{task}_history" for task in LEARNER}  # benchmarks/learners.py's recording learners
POOLS = ("recorded", "medium_replay", "history", "expert", "medium", "random")
SEED_BASE = {"history": 30_000, "expert": 40_000, "medium": 50_000, "random": 60_000}
EXPERT_EPISODES = 10  # DWBC's Setting 1: the first 10 expert trajectories ...
DE_SIZES = (1, 4, 7)  # ... of which these many form D_e (X = 90, 60, 30 % into D_o)
OTHER_EPISODES = 1000  # ... and the first 1000 random (or medium) ones in D_o
TRANSITIONS = 200_000  # the D4RL-manner corpora, per pool (D4RL: 1M)
REPLAY_WINDOW = 50  # medium_replay's cut: the mean return of this many consecutive history episodes


@dataclass(frozen=True)
class Take:
    """A corpus's share of a pool: its first episodes, at least ``episodes`` of
    them and at least ``transitions`` transitions (all of a finite pool with
    ``episodes=-1``); the first ``labelled`` are labelled expert."""

    pool: str
    episodes: int = 0
    transitions: int = 0
    labelled: int = 0

    def wants(self, taken_episodes: int, taken_transitions: int, pool_size: int | None) -> bool:
        if self.episodes < 0:
            return pool_size is None or taken_episodes < pool_size
        return taken_episodes < self.episodes or taken_transitions < self.transitions


def compositions(transitions: int = TRANSITIONS, other_episodes: int = OTHER_EPISODES) -> dict[str, tuple[Take, ...]]:
    """Corpus name -> what it takes from which pool (``other_episodes``: the random or medium
    episodes of D_o, the papers' 1000; fewer only for quick runs)."""
    out: dict[str, tuple[Take, ...]] = {"final": (Take("recorded", episodes=-1),),
                                        "final_snapshots": (Take("history", episodes=-1),),
                                        "medium_replay": (Take("medium_replay", episodes=-1),)}
    for other in ("random", "medium"):
        for k in DE_SIZES:
            out[f"expert_{other}_{k}"] = (Take("expert", EXPERT_EPISODES, labelled=k), Take(other, other_episodes))
    for pool in ("random", "medium"):
        out[pool] = (Take(pool, other_episodes, transitions),)
    out["medium_expert"] = (Take("medium", other_episodes, transitions), Take("expert", 0, transitions))
    return out


CORPORA = tuple(compositions())


# ---- which snapshots ---------------------------------------------------------


def read_log(snapshots: Path, learner: str) -> dict[str, Any]:
    path = Path(snapshots) / learner / "log.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise FileNotFoundError(f"learner log {path}: {exc}") from None


def choose_snapshots(scores: dict[str, Any]) -> dict[str, int]:
    """{"expert": index, "medium": index} from a learner's row of learners.json:
    the expert it names, and the snapshot between the untrained one and the
    expert whose return is nearest a third of the expert's held-out return.
    Snapshot 0 is never the medium one: it is the random end of the history
    (the ant's stands still, deterministically, for the alive bonus: 996)."""
    expert = int(scores["expert"]["index"])
    target = scores["expert"]["return"] / 3.0
    before = [s for s in scores["snapshots"] if 0 < s["index"] < expert]
    if not before:
        raise ValueError(f"learner of {scores['task']}: no snapshot before the expert ({expert}) to be the medium one")
    medium = min(before, key=lambda s: (abs(s["return"] - target), s["index"]))
    return {"expert": expert, "medium": int(medium["index"])}


def snapshot_level(learner: str, log: dict[str, Any], index: int) -> str:
    return f"snapshot:{learner}/{log['snapshots'][index]['file']}"


def history_plan(log: dict[str, Any], learner: str) -> list[PlannedEpisode]:
    """Snapshot k, once per episode the learner finished after it and before
    snapshot k + 1; in training order. The episodes after the last snapshot
    (the learner ran on, or stopped) are not in the plan."""
    snaps = log["snapshots"]
    plan: list[PlannedEpisode] = []
    for k in range(len(snaps) - 1):
        level = snapshot_level(learner, log, k)
        for _ in range(int(snaps[k + 1]["episodes_since_previous"])):
            plan.append(PlannedEpisode(SEED_BASE["history"] + len(plan), level, "unlabelled"))
    return plan


def real_history(log: dict[str, Any]) -> list[float]:
    """The training-episode returns that ``history_plan`` stands in for, in order."""
    return [float(r) for s in log["snapshots"][1:] for r in s["returns_since_previous"]]


def medium_replay_length(returns: Sequence[float], level: float, window: int = REPLAY_WINDOW) -> int:
    """How many of a learning history's first episodes form ``medium_replay``: up to and with the first
    at which the mean return of the last ``window`` reaches ``level`` (the medium snapshot's return)."""
    r = np.asarray(returns, dtype=np.float64)
    if len(r) >= window:
        means = np.convolve(r, np.ones(window) / window, mode="valid")  # means[j]: episodes j .. j + window - 1
        reached = np.flatnonzero(means >= level)
        if reached.size:
            return int(reached[0]) + window
    best = (f"its best mean over {window} episodes is {means.max():.1f}" if len(r) >= window
            else f"it has fewer than the {window} episodes of a mean")
    raise ValueError(f"the recorded history ({len(r)} episodes) never reaches the medium level {level:.1f}: {best}; "
                     f"run its learner on (benchmarks/learners.py)")


def recorded_plan(snapshots: Path, learner: str) -> list[PlannedEpisode]:
    """The recorded history of ``learner`` (``learners/<learner>/history/``) as planned episodes."""
    return [PlannedEpisode(e.seed, f"recorded:{learner}/{i}", "unlabelled")
            for i, e in enumerate(recorded_episodes(snapshots, learner))]


def recorded_episodes(snapshots: Path, learner: str) -> Iterator:
    from oil_nodes.sim.learning_history import chunk_files, read_history

    folder = Path(snapshots) / learner
    if not chunk_files(folder):
        raise FileNotFoundError(
            f"no recorded learning history in {folder}/history/: `python benchmarks/learners.py {learner}` "
            f"records it (the `final` corpus); `final_snapshots` is regenerated from the snapshots instead")
    return read_history(folder)


class Pools:
    """The six pools of one task, as planned episodes (finite: the histories and medium_replay;
    endless: the others). The recorded history is read when a corpus first takes from it."""

    def __init__(self, task_name: str, snapshots: Path, scores: dict[str, Any]):
        self.learner = LEARNER[task_name]
        self.snapshots = Path(snapshots)
        self.log = read_log(snapshots, self.learner)
        self.chosen = choose_snapshots(scores)
        self.history = history_plan(self.log, self.learner)
        self.history_learner = HISTORY_LEARNER[task_name]
        self._recorded: list[PlannedEpisode] | None = None
        self._medium_replay: int | None = None
        self.medium_return = float(next(s["return"] for s in scores["snapshots"] if s["index"] == self.chosen["medium"]))
        self.levels = {pool: snapshot_level(self.learner, self.log, i) for pool, i in self.chosen.items()}
        self.levels["random"] = "random"

    @property
    def recorded(self) -> list[PlannedEpisode]:
        if self._recorded is None:
            self._recorded = recorded_plan(self.snapshots, self.history_learner)
        return self._recorded

    @property
    def medium_replay_size(self) -> int:
        if self._medium_replay is None:
            returns = [e.episode_return for e in recorded_episodes(self.snapshots, self.history_learner)]
            try:
                self._medium_replay = medium_replay_length(returns, self.medium_return)
            except ValueError as exc:
                raise ValueError(f"{self.history_learner}: medium_replay: {exc}") from None
        return self._medium_replay

    def size(self, pool: str) -> int | None:
        return {"history": lambda: len(self.history), "recorded": lambda: len(self.recorded),
                "medium_replay": lambda: self.medium_replay_size}.get(pool, lambda: None)()

    def episode(self, pool: str, i: int) -> PlannedEpisode:
        if pool == "history":
            return self.history[i]
        if pool in ("recorded", "medium_replay"):
            return self.recorded[i]
        return PlannedEpisode(SEED_BASE[pool] + i, self.levels[pool], "unlabelled")


# ---- acting ------------------------------------------------------------------


def make_actor(task_name: str, level: str, spec: Any, seed: int = 0, snapshots: Path | None = None):
    """What acts at ``level`` (see the module docstring): an object with
    ``reset(episode_seed)`` and ``act(obs)``, whose actions depend on the
    episode's seed only."""
    if level.startswith("snapshot:"):
        from oil_nodes.snapshots import load_snapshot

        if snapshots is None:
            raise ValueError(f"level {level!r}: no snapshots directory given")
        return load_snapshot(Path(snapshots) / level.partition(":")[2], spec=spec).act_fn(stochastic=True, seed=seed)
    from oil_nodes.sim.demonstrators import has_demonstrators, make_demonstrator

    if has_demonstrators(task_name):  # a scripted demonstrator's level (its own "random" among them)
        return make_demonstrator(task_name, level, seed)
    if level == "random":
        box = SimpleNamespace(action_low=np.asarray(spec.action.low, dtype=np.float64),
                              action_high=np.asarray(spec.action.high, dtype=np.float64))
        return random_policy(box, seed)
    raise ValueError(f"task {task_name}: level {level!r} is not 'random' or 'snapshot:<learner>/<file>'")


class ReplayActor:
    """A recorded episode's actions, one per ``act``, whatever it observes (the
    episode's own seed resets the task to where they were recorded). The command
    that answers the last state, after the episode ended, repeats the last action."""

    def __init__(self, actions: np.ndarray):
        self.actions, self.i = actions, 0

    def reset(self, seed: int) -> None:
        self.i = 0

    def act(self, obs: Any) -> np.ndarray:
        action = self.actions[min(self.i, len(self.actions) - 1)]
        self.i += 1
        return action


class LevelActors:
    """``make_actor`` by level, the last one kept: consecutive episodes of a plan mostly share
    a level, so each run of them loads its snapshot once. A recorded history is read once."""

    def __init__(self, task: Any, snapshots: Path | None):
        self.task, self.snapshots = task, snapshots
        self.level, self.actor = None, None
        self.recorded: dict[str, list] = {}  # learner -> its recorded episodes

    def __call__(self, level: str) -> Any:
        if level != self.level:
            self.level, self.actor = level, self._make(level)
        return self.actor

    def _make(self, level: str) -> Any:
        if not level.startswith("recorded:"):
            return make_actor(self.task.name, level, self.task.spec, snapshots=self.snapshots)
        from oil_nodes.sim.learning_history import read_history, spec_actions

        learner, _, index = level.partition(":")[2].rpartition("/")
        if learner not in self.recorded:
            self.recorded[learner] = list(read_history(Path(self.snapshots) / learner))
        return ReplayActor(spec_actions(self.task, self.recorded[learner][int(index)]))


def rollouts(task: Any, plan: Sequence[PlannedEpisode], snapshots: Path) -> Iterator[tuple[PlannedEpisode, Any]]:
    """(planned episode, its actor) in plan order."""
    actors = LevelActors(task, snapshots)
    for ep in plan:
        yield ep, actors(ep.level)


def run_plan(task: Any, snapshots: Path, plan: Sequence[PlannedEpisode],
             progress: Callable[[int, int], None] | None = None) -> list[EpisodeResult]:
    """Run ``plan`` in-process on ``task`` (a SimTask), without writing anything."""
    out = []
    for i, (ep, actor) in enumerate(rollouts(task, plan, snapshots)):
        out.append(run_episode(task, actor, ep.seed))
        if progress is not None:
            progress(i + 1, len(plan))
    return out


def compare_histories(real: Sequence[float], regenerated: Sequence[float], bins: int = 30) -> dict[str, Any]:
    """Return histograms of the two histories on shared bins, means and quantiles,
    and the Kolmogorov-Smirnov distance (max |F_real - F_regenerated|)."""
    a, b = np.asarray(real, dtype=np.float64), np.asarray(regenerated, dtype=np.float64)
    if a.size == 0 or b.size == 0:
        raise ValueError("compare_histories: an empty history")
    edges = np.linspace(min(a.min(), b.min()), max(a.max(), b.max()), bins + 1)
    grid = np.sort(np.concatenate([a, b]))
    ks = np.max(np.abs(np.searchsorted(np.sort(a), grid, side="right") / a.size
                       - np.searchsorted(np.sort(b), grid, side="right") / b.size))
    q = [0.1, 0.5, 0.9]
    return {
        "episodes": [int(a.size), int(b.size)],
        "mean": [round(float(a.mean()), 2), round(float(b.mean()), 2)],
        "quantiles_10_50_90": [[round(float(x), 2) for x in np.quantile(a, q)],
                               [round(float(x), 2) for x in np.quantile(b, q)]],
        "ks_distance": round(float(ks), 4),
        "bin_edges": [round(float(e), 2) for e in edges],
        "real_counts": np.histogram(a, edges)[0].tolist(),
        "regenerated_counts": np.histogram(b, edges)[0].tolist(),
    }
