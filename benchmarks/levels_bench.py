#!/usr/bin/env python3
"""Demonstrator quality per task and level, measured in-process.

For every task: the expert and the uniform-random reference returns over 100
seeded episodes (seeds 0..99; these define the normalized score, 0 = random,
100 = expert, and are the values stored in oil_nodes.sim.tasks.TASKS), then the
normalized score of every level and of the skill knob over 20 held-out seeded
episodes (seeds 1000..1019). Prints a table and one JSON line.

    python benchmarks/levels_bench.py [--tasks reacher] [--episodes 20]
        [--reference-episodes 100] [--out benchmarks/results/demonstrator_levels.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

try:
    import oil_nodes.sim  # noqa: F401
except ImportError:  # not installed: use the source tree
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src" / "oil_nodes"))

import numpy as np

from oil_nodes.atomic import write_text
from oil_nodes.sim import LEVELS, TASKS, evaluate, make_demonstrator, make_task, random_policy
from oil_nodes.sim.tasks import BUNDLED, normalized_score

SKILLS = (0.0, 0.25, 0.5, 0.75, 1.0)
LEVEL_SEED0 = 1000  # held out from the reference seeds 0..99
STALE_TOLERANCE = 0.5  # normalized points between stored and measured references


def measure(task_name: str, episodes: int, reference_episodes: int) -> dict:
    task = make_task(task_name)
    d = TASKS[task_name]
    t0 = time.perf_counter()
    ref_seeds = range(reference_episodes)
    expert = evaluate(task, make_demonstrator(task_name, "expert", seed=0), ref_seeds)
    rand = evaluate(task, random_policy(task, seed=0), ref_seeds)
    measured = dict(d.__dict__, random_return=rand.mean, expert_return=expert.mean)
    measured_def = type(d)(**measured)

    rows = {}
    seeds = range(LEVEL_SEED0, LEVEL_SEED0 + episodes)
    for level in list(LEVELS) + [f"skill:{s:g}" for s in SKILLS]:
        summary = evaluate(task, make_demonstrator(task_name, level, seed=0), seeds)
        scores = np.array([normalized_score(measured_def, r) for r in summary.returns])
        rows[level] = {
            "normalized_mean": float(scores.mean()),
            "normalized_std": float(scores.std()),
            "return_mean": summary.mean,
            "return_std": summary.std,
            "length_mean": float(np.mean(summary.lengths)),
        }
    stale = abs(normalized_score(d, expert.mean) - 100.0) > STALE_TOLERANCE or abs(
        normalized_score(d, rand.mean)
    ) > STALE_TOLERANCE
    return {
        "env_id": d.env_id,
        "reference_episodes": reference_episodes,
        "expert_return": expert.mean,
        "expert_return_std": expert.std,
        "random_return": rand.mean,
        "random_return_std": rand.std,
        "stored_expert_return": d.expert_return,
        "stored_random_return": d.random_return,
        "stored_references_stale": bool(stale),
        "published": dict(d.published),
        "episodes": episodes,
        "levels": rows,
        "seconds": time.perf_counter() - t0,
    }


def print_table(results: dict) -> None:
    for name, r in results.items():
        print(f"\n{name} ({r['env_id']})")
        print(
            f"  expert reference  {r['expert_return']:10.3f} +- {r['expert_return_std']:.3f}"
            f"   random {r['random_return']:.3f} +- {r['random_return_std']:.3f}"
            f"   ({r['reference_episodes']} seeds)"
        )
        if r["stored_references_stale"]:
            print(
                f"  WARNING: stored references ({r['stored_expert_return']}, {r['stored_random_return']}) "
                "differ from these; update TASKS in oil_nodes/sim/tasks.py"
            )
        print("  published: " + ", ".join(f"{k} {v:g}" for k, v in r["published"].items()))
        print(f"  {'level':<12} {'normalized':>10} {'+-':>6} {'return':>10} {'length':>7}   ({r['episodes']} seeds)")
        for level, row in r["levels"].items():
            print(
                f"  {level:<12} {row['normalized_mean']:10.1f} {row['normalized_std']:6.1f}"
                f" {row['return_mean']:10.2f} {row['length_mean']:7.1f}"
            )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="*", default=list(BUNDLED), choices=list(BUNDLED))
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--reference-episodes", type=int, default=100)
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here (atomically)")
    args = ap.parse_args(argv)

    results = {name: measure(name, args.episodes, args.reference_episodes) for name in args.tasks}
    print_table(results)
    line = json.dumps({"benchmark": "demonstrator_levels", "tasks": results}, sort_keys=True)
    print(line)
    if args.out is not None:
        write_text(args.out, line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
