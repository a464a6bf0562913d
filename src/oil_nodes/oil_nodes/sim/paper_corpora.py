"""Paper-scale corpora of the locomotion tasks, regenerated from committed
learner snapshots (``learners/<task>/``, see ``oil_nodes.snapshots``).

So far: the ``final`` corpus (COIL's setting), the learning history. The
learner's own replay cannot be regenerated, so each committed snapshot is
rolled out in training order, with its stochastic actions, for as many
episodes as the learner finished between that snapshot and the next
(``log.json`` lists those under the next snapshot). ``compare_histories``
says how close the regenerated history is to the real one: the two return
histograms on shared bins, their means, and the Kolmogorov-Smirnov distance.

Every rollout is seeded: episode i of a corpus has seed ``SEED_BASE[corpus] + i``
(apart from the evaluation seeds, 0..999 and 1000..1019), and its action
noise depends on that seed only. This module does not import rclpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from oil_nodes.sim.evaluate import EpisodeResult, run_episode

SEED_BASE = {"final": 30_000}


@dataclass(frozen=True)
class PlannedRollout:
    snapshot: int  # index in learners/<task>/log.json
    stochastic: bool
    seed: int
    label: str  # "expert" or "unlabelled"


def final_plan(log: dict[str, Any]) -> list[PlannedRollout]:
    """Snapshot k, once per episode the learner finished after it and before
    snapshot k + 1; in training order. The episodes after the last snapshot
    (the learner ran on, or stopped) are not in the plan."""
    snaps = log["snapshots"]
    plan: list[PlannedRollout] = []
    for k in range(len(snaps) - 1):
        for _ in range(int(snaps[k + 1]["episodes_since_previous"])):
            plan.append(PlannedRollout(int(snaps[k]["index"]), True, SEED_BASE["final"] + len(plan), "unlabelled"))
    return plan


def real_history(log: dict[str, Any]) -> list[float]:
    """The training-episode returns that ``final_plan`` stands in for, in order."""
    return [float(r) for s in log["snapshots"][1:] for r in s["returns_since_previous"]]


def run_plan(task: Any, snapshot_dir: Path, log: dict[str, Any], plan: Sequence[PlannedRollout],
             progress: Callable[[int, int], None] | None = None) -> list[EpisodeResult]:
    """Run ``plan`` in-process on ``task`` (a SimTask), each snapshot loaded once."""
    from oil_nodes.snapshots import load_snapshot

    files = {int(s["index"]): s["file"] for s in log["snapshots"]}
    actors: dict[tuple[int, bool], Any] = {}
    out = []
    for i, p in enumerate(plan):
        key = (p.snapshot, p.stochastic)
        if key not in actors:
            actors.clear()  # the plan is in snapshot order: keep one loaded
            actors[key] = load_snapshot(Path(snapshot_dir) / files[p.snapshot], spec=task.spec).act_fn(
                stochastic=p.stochastic)  # the noise: from each episode's seed
        out.append(run_episode(task, actors[key], p.seed))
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
