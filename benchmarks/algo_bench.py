#!/usr/bin/env python3
"""Quality of BC-all, BC-expert, BC top-10%, COIL, DWBC and BCND on the bundled corpora.

For every task and corpus in bags/ (mixed: the DWBC setting; history: the
COIL setting): ingest the mcap bag, train each algorithm with each seed, and
evaluate the final policy in closed loop in-process (MuJoCo; the
policy_server tests show ROS gives the same) on held-out seeds. Reports the
normalized score mean and std per algorithm and corpus next to the behaviour
in the data (mean and best 1% of its episodes), the training time, DWBC's
time per 1,000 gradient steps as a ratio to BC's, and draws the COIL seed's
Figure 1 on our data (BC on the top 10/25/50/100% of each history corpus).

Each (corpus, algorithm) trains all its seeds in one batched run (one
checkpoint per seed, each the single run of its seed); the runs are spread
over --jobs worker processes (one torch thread each).

Writes benchmarks/results/algos.json (printed as one JSON line),
algos.md (the table) and coil_figure1.png.

    python benchmarks/algo_bench.py [--quick] [--seeds 5] [--jobs N] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from itertools import groupby
from pathlib import Path

import numpy as np

from common import RESULTS, emit
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.compute import CLUSTER_HELP, connect
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest
from oil_nodes.sim import evaluate, make_task
from oil_nodes.sim.tasks import config_path
from oil_nodes.train import train

REPO = Path(__file__).resolve().parents[1]
ALGOS = ("bc", "bc_expert", "bc_topk", "coil", "dwbc", "bcnd")
EVAL_SEED0 = 5000  # apart from the corpora's seeds and the reference seeds

# Budgets per algorithm (full run). COIL's length is set by its curriculum:
# N trajectories per stage, L x N steps each, until the pool is empty.
FULL = {
    "bc": {"steps": 10_000}, "bc_expert": {"steps": 10_000}, "bc_topk": {"steps": 10_000, "top_percent": 10.0},
    "coil": {}, "dwbc": {"steps": 10_000}, "bcnd": {},
}
QUICK = {
    "bc": {"steps": 150}, "bc_expert": {"steps": 150}, "bc_topk": {"steps": 150, "top_percent": 10.0},
    "coil": {"loops_per_trajectory": 5, "num_trajectories": 4, "pretrain_steps": 50}, "dwbc": {"steps": 150},
    "bcnd": "quick",
}
EVAL_EPISODES = {"reacher": 20, "inverted_double_pendulum": 10}


def behaviour(task, ds: Dataset) -> dict:
    scores = np.sort([task.normalized_score(float(r)) for r in ds.returns()])[::-1]
    best = scores[: max(1, math.ceil(0.01 * len(scores)))]
    return {"mean": float(scores.mean()), "best_1pct": float(best.mean()), "episodes": len(scores)}


def bcnd_quick_config() -> dict:
    from oil_nodes.learn import bcnd

    c = bcnd.Config()
    quick = {}
    for name, value in (("steps", 100), ("iterations", 2), ("ensemble", 2), ("steps_per_iteration", 100)):
        if hasattr(c, name):
            quick[name] = value
    return quick


def train_and_score(job: dict) -> list[dict]:
    """One training run of all the job's seeds (batched) and the closed-loop evaluation of
    each seed's checkpoint (in a worker process); one record per seed."""
    t0 = time.perf_counter()
    out = train(job["dataset"], job["algo"], job["out"], job["config"], seeds=job["seeds"])
    seconds = time.perf_counter() - t0
    task = make_task(job["task"])
    records = []
    for seed, path, m in zip(job["seeds"], out["checkpoints"], out["member_metrics"]):
        score = evaluate(task, Checkpoint.load(path).act, range(EVAL_SEED0, EVAL_SEED0 + job["episodes"])).normalized_score
        # training only, not loading or saving; per seed: the batch's time over its seeds
        ms_per_step = 1000 * m["elapsed_s"] / m["steps"] / len(job["seeds"]) if m["steps"] else None
        records.append({**job, "seed": seed, "score": float(score), "train_s": seconds / len(job["seeds"]),
                        "ms_per_step": ms_per_step})
    return records


def run(args) -> dict:
    work = Path(tempfile.mkdtemp(prefix="oil_algo_bench_"))
    budgets = QUICK if args.quick else FULL
    seeds = list(range(1 if args.quick else args.seeds))
    tasks = ["reacher"] if args.quick else ["reacher", "inverted_double_pendulum"]
    results: dict = {"quick": args.quick, "seeds": seeds, "jobs": args.jobs, "corpora": {}}
    jobs = []
    for task_name in tasks:
        task = make_task(task_name)
        episodes = 2 if args.quick else EVAL_EPISODES[task_name]
        for corpus in ("mixed", "history"):
            name = f"{task_name}_{corpus}"
            path = work / f"{name}.oilds"
            ingest([REPO / "bags" / f"{name}_mcap"], config_path(task_name), path)
            ds = Dataset.load(path)
            results["corpora"][name] = {"behaviour": behaviour(task, ds), "algorithms": {}}
            runs = [(algo, budgets[algo] if budgets[algo] != "quick" else bcnd_quick_config()) for algo in ALGOS
                    if (algo not in ("bc_expert", "dwbc") or "expert" in ds.labels()) and algo in args.only]
            if corpus == "history" and "figure1" in args.only:  # the COIL seed's Figure 1: BC on the top x%
                runs += [(f"top{pct}", {**budgets["bc"], "top_percent": float(pct)}) for pct in (10, 25, 50, 100)]
            for key, config in runs:
                algo = "bc_topk" if key.startswith("top") else key
                jobs.append(dict(task=task_name, corpus=name, key=key, algo=algo, config=config, seeds=seeds,
                                 episodes=episodes, dataset=str(path),
                                 out=str(work / f"{name}_{key}_{{seed}}.safetensors")))
    done: list[dict] = []
    # One torch thread per worker (oil_nodes.learn's default): runs in parallel scale, one run's threads do not.
    with connect(args.cluster, args.jobs, ship=[Path(__file__).parent], inline=False) as backend:
        results["cluster"] = backend.describe()
        for i, records in enumerate(backend.map(train_and_score, jobs), start=1):
            done += records
            r = records[0]
            print(f"  [{i}/{len(jobs)}] {r['corpus']:<30} {r['key']:<10} seeds {r['seeds']}: "
                  + " ".join(f"{x['score']:.1f}" for x in records) + f"  ({r['train_s'] * len(records):.1f} s)",
                  file=sys.stderr, flush=True)
    figure: dict = {}
    step_times: dict[str, list[float]] = {"bc": [], "dwbc": []}
    for (name, key), rs in groupby(sorted(done, key=lambda r: (r["corpus"], r["key"], r["seed"])),
                                   key=lambda r: (r["corpus"], r["key"])):
        rs = list(rs)
        scores = [r["score"] for r in rs]
        summary = {"mean": float(np.mean(scores)), "std": float(np.std(scores)), "scores": scores}
        if key.startswith("top"):
            figure.setdefault(name, {})[int(key[3:])] = summary
            continue
        results["corpora"][name]["algorithms"][key] = {**summary,
                                                       "train_s": float(np.mean([r["train_s"] for r in rs]))}
        if key in step_times:
            step_times[key] += [r["ms_per_step"] for r in rs if r["ms_per_step"]]
    for row in results["corpora"].values():  # the table's column order
        row["algorithms"] = {a: row["algorithms"][a] for a in ALGOS if a in row["algorithms"]}
    results["figure1"] = {name: dict(sorted(points.items())) for name, points in figure.items()}
    if step_times["bc"] and step_times["dwbc"]:
        bc_s, dwbc_s = float(np.mean(step_times["bc"])), float(np.mean(step_times["dwbc"]))
        results["seconds_per_1000_steps"] = {"bc": round(bc_s, 3), "dwbc": round(dwbc_s, 3)}
        results["dwbc_over_bc_time_per_step"] = round(dwbc_s / bc_s, 3)
    return results


def merge(old: dict, new: dict, only: list[str]) -> dict:
    """``old`` with the rows of ``only`` replaced by ``new``'s."""
    out = {**old, "reran": sorted(only)}
    for name, row in new["corpora"].items():
        kept = {a: v for a, v in old["corpora"].get(name, {}).get("algorithms", {}).items() if a not in only}
        merged = {**kept, **row["algorithms"]}
        out["corpora"][name]["algorithms"] = {a: merged[a] for a in ALGOS if a in merged}
    if "figure1" in only:
        out["figure1"] = new["figure1"]
    for key in ("seconds_per_1000_steps", "dwbc_over_bc_time_per_step"):
        if key in new:
            out[key] = new[key]
    return out


def write_table(results: dict, path: Path) -> None:
    lines = ["| corpus | data mean | data best 1% | " + " | ".join(ALGOS) + " |",
             "|---|---|---|" + "---|" * len(ALGOS)]
    for name, row in results["corpora"].items():
        cells = []
        for algo in ALGOS:
            a = row["algorithms"].get(algo)
            cells.append(f"{a['mean']:.1f} ± {a['std']:.1f} ({a['train_s']:.0f} s)" if a else "n/a")
        b = row["behaviour"]
        lines.append(f"| {name} | {b['mean']:.1f} | {b['best_1pct']:.1f} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"normalized score, mean ± std over seeds {results['seeds']} (training time per seed: its share of "
                 f"the run that trains all seeds as one batched model). "
                 f"DWBC / BC time per gradient step: {results.get('dwbc_over_bc_time_per_step', 'n/a')}")
    path.write_text("\n".join(lines) + "\n")


def draw_figure(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name, points in results["figure1"].items():
        points = {int(k): v for k, v in points.items()}  # JSON made the keys strings
        pcts = sorted(points)
        ax.errorbar(pcts, [points[p]["mean"] for p in pcts], [points[p]["std"] for p in pcts], marker="o",
                    capsize=3, label=name)
    ax.set_xlabel("BC on the top x% of episodes by return")
    ax.set_ylabel("normalized score")
    ax.set_xticks([10, 25, 50, 100])
    ax.set_title("Quantity against quality (COIL seed, Figure 1)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one task, one seed, tiny budgets (what the tests run)")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="training runs in parallel")
    ap.add_argument("--only", nargs="+", default=list(ALGOS) + ["figure1"], choices=list(ALGOS) + ["figure1"],
                    help="rerun just these (after changing their defaults); the other rows stay as in --out. "
                         "Name bc with dwbc to remeasure their time ratio")
    ap.add_argument("--out", type=Path, default=RESULTS / "algos.json")
    ap.add_argument("--cluster", help=CLUSTER_HELP)
    args = ap.parse_args()
    rerun = set(args.only) != set(ALGOS) | {"figure1"}
    results = run(args)
    if rerun and args.out.is_file():  # the rest of the rows come from the last full run
        results = merge(json.loads(args.out.read_text()), results, args.only)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_table(results, args.out.with_suffix(".md"))
    draw_figure(results, args.out.with_name(args.out.stem.replace("algos", "coil_figure1") + ".png"))
    emit({"benchmark": "algos", **results}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
