#!/usr/bin/env python3
"""The papers' tables on the locomotion corpora: BC-all, BC-expert, BC top-10%,
COIL, DWBC and BCND, each trained with several seeds and scored in closed loop.

The corpora come from ``make corpora`` (``out/corpora/<task>_<corpus>.oilds``).
Which algorithms run on which corpus (``PLAN``): the COIL setting (``final``,
the recorded learning history, and ``final_snapshots``, the one regenerated
from snapshots; and the D4RL-manner ``random``, ``medium``, ``medium_replay``,
``medium_expert``) gets BC-all,
BC top-10%, COIL and BCND; the DWBC setting (``expert_random_K``,
``expert_medium_K``) gets BC-all, BC-expert, DWBC and BCND.

Budgets (``budget``) follow the papers where they say: COIL's curriculum per
dataset (N, alpha, L, lr, pre-training of the COIL code's spec for the D4RL
dataset of that kind: ``final`` is a learning history, so it takes the
medium-replay spec, as ``medium_replay`` does; ant has no COIL spec and takes walker2d's), BC 100k
gradient steps (the COIL code's BC baseline), DWBC ``--dwbc-steps`` (1e5,
as every recorded part ran; the code's is 5e5), BCND 5 members x 2
iterations. Each final policy is scored on 10 held-out episodes (seeds 5000..)
of up to 1000 steps, D4RL-normalized, beside the behaviour in the data.

A run is a list of parts, one per (task, corpus, algorithm), all seeds of a
part trained as one batched model. Every finished part is written to
``--out`` (``benchmarks/results/paper.json``) at once and skipped by the next
run, so the benchmark resumes where it was stopped: run it again with the
same arguments. A part recorded on fewer seeds at the same budget and on the
same corpus (``--seeds 3`` before, ``--seeds 5`` now) trains only the missing
seeds and keeps the others, each seed naming the dataset it read. A part of an
algorithm that reads no labels (BC-all, BC top-10%, COIL, BCND) recorded on another
corpus of the task with the same data is copied, not trained again
(``same_data_part``): the DWBC setting's ``_1``, ``_4`` and ``_7`` differ only in
which episodes are labelled. ``paper.md`` is the table, with the papers' numbers beside.

    python benchmarks/paper_bench.py [--tasks hopper ...] [--corpora final ...] [--algos coil ...]
                                     [--seeds 5] [--jobs 1] [--dwbc-steps 100000] [--quick]

A variant (``--variant NAME --config '{"d_update_every": 100}'``) trains the
algorithms with those options over their budget and is recorded apart, under
the corpus's ``variants`` (and paper.md's second table), so the main table
keeps the defaults: that is how the evidence for a default is kept. It runs at
its defaults' budget, or is refused: a variant's other steps go in --config.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import RESULTS, update_results
from dwbc_weights import weights_by_source
from oil_nodes.atomic import write_text
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.compute import CLUSTER_HELP, connect, gpus_for
from oil_nodes.dataset import Dataset
from oil_nodes.sim import TASKS as TASK_DEFS, evaluate, make_task
from oil_nodes.train import train

REPO = Path(__file__).resolve().parents[1]
TASKS = ("hopper", "walker2d", "halfcheetah", "ant")
ALGOS = ("bc", "bc_expert", "bc_topk", "coil", "dwbc", "bcnd")
COIL_SETTING = ("final", "final_snapshots", "random", "medium", "medium_replay", "medium_expert")
DWBC_SETTING = tuple(f"expert_{o}_{k}" for o in ("random", "medium") for k in (1, 4, 7))
PLAN = {**{c: ("bc", "bc_topk", "coil", "bcnd") for c in COIL_SETTING},
        **{c: ("bc", "bc_expert", "dwbc", "bcnd") for c in DWBC_SETTING}}
EVAL_SEED0, EVAL_EPISODES = 5000, 10
LABEL_BLIND = ("bc", "bc_topk", "coil", "bcnd")  # read no episode labels: train alike on any labelling of a dataset
D4RL_MANNER = ("random", "medium", "medium_replay", "medium_expert")
# The rows the tables are to hold (paper.md lists every one, run or not): each task's recorded history and
# the DWBC setting with their PLAN, and the D4RL-manner corpora with COIL and its two BC baselines.
TABLE_ROWS = {**{(t, c): PLAN[c] for t in TASKS for c in ("final",) + DWBC_SETTING},
              **{(t, c): ("bc", "bc_topk", "coil") for t in ("hopper", "walker2d", "halfcheetah") for c in D4RL_MANNER}}
# Why a row of TABLE_ROWS is not there, where it is not simply waiting for CPU time.
NOT_RUN_WHY = {
    ("ant", "final"): "the ant's recording learner (`benchmarks/learners.py ant_history`) has not been run",
}

PART_MINUTES = (20, 90)  # one part's 5 seeds on one core of the 2-core machine these ran on (train_s in paper.json)
WAITING = "waiting for CPU time"
FEWER_SEEDS = "run on fewer than the 5 seeds called for, the rest waiting for CPU time"


# The COIL code's specs (N = bc_traj_limit, alpha = 1 - filter_tau, L, lr, pre-training steps):
# rd/md/mr/me are D4RL's random / medium / medium-replay / medium-expert.
COIL_SPECS = {
    ("hopper", "rd"): (1, 0.15, 50, 3e-5, 0), ("hopper", "md"): (2, 0.10, 200, 3e-5, 20000),
    ("hopper", "mr"): (2, 0.10, 100, 3e-5, 0), ("hopper", "me"): (2, 0.10, 200, 1e-4, 20000),
    ("walker2d", "rd"): (400, 0.15, 100, 3e-5, 0), ("walker2d", "md"): (2, 0.15, 200, 1e-4, 40000),
    ("walker2d", "mr"): (1, 0.15, 50, 3e-5, 0), ("walker2d", "me"): (10, 0.10, 200, 1e-4, 40000),
    ("halfcheetah", "rd"): (1, 0.15, 100, 3e-5, 0), ("halfcheetah", "md"): (1, 0.15, 200, 1e-4, 40000),
    ("halfcheetah", "mr"): (1, 0.15, 400, 1e-4, 0), ("halfcheetah", "me"): (4, 0.20, 800, 1e-4, 20000),
}
COIL_KIND = {"final": "mr", "final_snapshots": "mr", "random": "rd", "medium": "md", "medium_replay": "mr",
             "medium_expert": "me"}

# The papers' numbers, raw returns, mean (std) over 5 seeds: the COIL poster's Tables 1
# and 2 (NIPS-Poster-COIL.png in apexrl/COIL, read by eye). Table 2 is on D4RL v0, whose
# random / medium / medium-expert our corpora of those names mirror; its "expert" is
# D4RL's reference score (our tasks' expert_return), and its BC is the authors' run.
# DWBC's Setting-1 table is in the paper (arXiv 2207.10050, Table 1) only; no public
# source read here gives it.
D4RL_V0 = {  # (task, corpus): behaviour, best 1 %, BC (std), COIL (std)
    ("hopper", "random"): (295.1, 340.4, (330.1, 3.5), (378.5, 15.2)),
    ("hopper", "medium"): (1018.1, 3076.4, (1690.1, 852.0), (3012.0, 332.2)),
    ("hopper", "medium_expert"): (1846.8, 3735.7, (3527.4, 504.1), (3615.5, 168.9)),
    ("walker2d", "random"): (1.1, 25.0, (171.0, 59.3), (320.5, 70.7)),
    ("walker2d", "medium"): (496.4, 3616.8, (1521.9, 1381.3), (2184.5, 1279.2)),
    ("walker2d", "medium_expert"): (1059.7, 5133.4, (3488.6, 1815.1), (4012.3, 1463.0)),
    ("halfcheetah", "random"): (-302.6, -85.4, (-124.3, 60.6), (-0.3, 0.7)),
    ("halfcheetah", "medium"): (3944.9, 4327.7, (3276.4, 1500.7), (4319.6, 243.7)),
    ("halfcheetah", "medium_expert"): (8054.4, 12765.4, (633.2, 2152.9), (10535.6, 3334.9)),
}
_TABLE_1 = {  # COIL's final buffers; ours are final (recorded) and final_snapshots (regenerated)
    "hopper": {"source": "COIL poster, Table 1", "expert": 3163.3, "behaviour": 974.5,
               "bc": [1480.4, 800.2], "coil": [2872.5, 133.9]},
    "walker2d": {"source": "COIL poster, Table 1", "expert": 4866.03, "behaviour": 2684.9,
                 "bc": [2099.6, 2101.3], "coil": [4391.3, 697.8]},
    "halfcheetah": {"source": "COIL poster, Table 1", "expert": 9739.1, "behaviour": 7122.4,
                    "bc": [6125.6, 3910.9], "coil": [9328.5, 1940.6]},
}
NOT_IN_PAPER = {"medium_replay": "not in the COIL poster (its Table 2 has D4RL's random, medium and medium-expert)"}
PAPER = {
    **{f"{task}/{corpus}": row for task, row in _TABLE_1.items() for corpus in ("final", "final_snapshots")},
    **{f"{task}/{corpus}": {"source": "COIL poster, Table 2 (D4RL v0)", "expert": TASK_DEFS[task].expert_return,
                            "behaviour": behaviour, "best_1pct": best, "bc": list(bc), "coil": list(coil)}
       for (task, corpus), (behaviour, best, bc, coil) in D4RL_V0.items()},
}


def budget(task: str, corpus: str, algo: str, dwbc_steps: int, quick: bool) -> dict:
    if quick:
        return {"bc": {"steps": 100}, "bc_expert": {"steps": 100}, "bc_topk": {"steps": 100, "top_percent": 10.0},
                "coil": {"num_trajectories": 2, "loops_per_trajectory": 10, "pretrain_steps": 20, "max_stages": 4},
                "dwbc": {"steps": 100}, "bcnd": {"members": 2, "steps_per_iteration": 50}}[algo]
    if algo == "coil":
        n, alpha, loops, lr, pretrain = COIL_SPECS[("walker2d" if task == "ant" else task, COIL_KIND[corpus])]
        return {"num_trajectories": n, "alpha": alpha, "loops_per_trajectory": loops, "lr": lr,
                "pretrain_steps": pretrain}
    return {"bc": {"steps": 100_000}, "bc_expert": {"steps": 100_000},
            "bc_topk": {"steps": 100_000, "top_percent": 10.0}, "dwbc": {"steps": dwbc_steps},
            "bcnd": {"members": 5, "iterations": 2, "steps_per_iteration": 20_000}}[algo]


def defaults_budget_matches(defaults: dict, base: dict, options: dict) -> bool:
    """Whether a variant with ``options`` over ``base`` differs from the recorded defaults'
    part only in those options."""
    recorded = {k: v for k, v in defaults["config"].items() if k not in options}
    return recorded == {k: v for k, v in base.items() if k not in options}


def behaviour(task, ds: Dataset) -> dict:
    """The behaviour in the data: episode returns, mean and mean of the best 1 %, raw and normalized."""
    returns = np.sort(np.asarray(ds.returns(), dtype=np.float64))[::-1]
    best = returns[: max(1, math.ceil(0.01 * returns.size))]
    return {"episodes": int(returns.size), "transitions": len(ds), "expert_episodes": ds.labels().count("expert"),
            "return_mean": round(float(returns.mean()), 2), "return_best_1pct": round(float(best.mean()), 2),
            "normalized_mean": round(float(task.normalized_score(returns.mean())), 2),
            "normalized_best_1pct": round(float(task.normalized_score(best.mean())), 2)}


def die_with_parent() -> None:
    """A worker ends when the run that started it does (killed, not Ctrl-C'd: SIGTERM reaches
    only the parent), instead of training on for an hour (Linux's PR_SET_PDEATHSIG)."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the worker may outlive a killed run
        pass


def run_part(part: dict) -> dict:
    """Train one part's seeds (batched) and score each seed's policy in closed loop (a worker process)."""
    t0 = time.perf_counter()
    curves: list[list[dict]] = [[] for _ in part["seeds"]]
    said = [t0]  # when a progress line last went out

    def progress(p: dict) -> None:  # each seed's losses at every log (DWBC: d and the weights' means)
        for curve, losses in zip(curves, p.get("member_losses", [p["losses"]])):
            curve.append({"step": p["step"], **{k: round(v, 5) for k, v in losses.items()}})
        if time.perf_counter() - said[0] >= part["progress_every_s"]:  # a part may train for an hour
            said[0] = time.perf_counter()
            of = f" of {p['total_steps']:,}" if p["total_steps"] else ""
            print(f"    {part['key']} {part['algo']} seeds {part['seeds']}: step {p['step']:,}{of} ({p['stage']}), "
                  f"{p['elapsed_s'] / 60:.1f} min", file=sys.stderr, flush=True)

    out = train(part["dataset"], part["algo"], part["out"], part["config"], seeds=part["seeds"], progress=progress,
                device=part.get("device", "cpu"))
    train_s = time.perf_counter() - t0
    task = make_task(part["task"])
    seeds = range(EVAL_SEED0, EVAL_SEED0 + part["episodes"])
    per_seed = []
    dataset = Dataset.load(part["dataset"]) if part["algo"] == "dwbc" else None
    for seed, path in zip(part["seeds"], out["checkpoints"]):
        checkpoint = Checkpoint.load(path)
        s = evaluate(task, checkpoint.act, seeds)
        per_seed.append({"seed": seed, "return": round(s.mean, 2), "normalized": round(s.normalized_score, 2),
                         "returns": [round(r, 2) for r in s.returns], "lengths": list(s.lengths),
                         "outcomes": [e.outcome for e in s.episodes], "curve": curves[len(per_seed)][::10]})
        if dataset is not None:  # where its weight went: is D_o misjudged? (dwbc_weights.py)
            per_seed[-1]["weights_by_source"] = weights_by_source(dataset, checkpoint)
        if part["algo"] == "coil":
            per_seed[-1]["curriculum"] = curriculum(checkpoint.metrics)
    return summary(part, per_seed, train_s)


def summary(part: dict, per_seed: list[dict], train_s: float) -> dict:
    """A part's record from its seeds' scores (all of them: a part split over tasks is merged first)."""
    returns = [p["return"] for p in per_seed]
    normalized = [p["normalized"] for p in per_seed]
    return {"key": part["key"], "config": part["config"], "options": part["options"],
            "seeds": [p["seed"] for p in per_seed], "per_seed": per_seed,
            "return_mean": round(float(np.mean(returns)), 2), "return_std": round(float(np.std(returns)), 2),
            "normalized_mean": round(float(np.mean(normalized)), 2), "normalized_std": round(float(np.std(normalized)), 2),
            "train_s": round(train_s, 1), "eval_episodes": part["episodes"]}


def topped_up(done: dict | None, seeds: list[int], config: dict, recorded: dict, about: dict) -> list[dict]:
    """The seeds of a recorded part that a run over more seeds keeps (their per-seed records,
    each naming the dataset it read): those of a part at the same budget whose seeds begin
    ``seeds``, on the same dataset or on a rebuild of it (``record_part``: the same episodes and
    returns, floats' last digits apart). A seed trains alike alone or in any batch (see
    ``split``; bit for bit for vector observations, to rounding for images on some CPUs), so only the
    missing seeds train."""
    if not done or done["config"] != config:
        return []
    sha = done.get("dataset_sha256")
    # the row's behaviour is that of its latest part's dataset: it stands for this part's only if that is this one's
    rebuilt = recorded.get("dataset_sha256") == sha and recorded.get("behaviour") == about["behaviour"]
    if sha != about["dataset_sha256"] and not rebuilt:
        return []
    n = len(done["seeds"])
    if n >= len(seeds) or done["seeds"] != seeds[:n]:
        return []
    return [{"dataset_sha256": sha, **s} for s in done["per_seed"]]


def same_data_part(doc: dict, name: str, algo: str, variant: str | None, config: dict, about: dict,
                   seeds: list[int], episodes: int) -> dict | None:
    """A part recorded on another corpus of the task that stands for this one, marked
    ``same_data_as``: a label-blind algorithm at this budget, seeds and scoring, every seed on a
    dataset of this one's sha256. That hashes the arrays only (observations, actions, rewards,
    terminals, timeouts: the same episodes), not the labels, which the meta holds."""
    if algo not in LABEL_BLIND:
        return None
    task = name.partition("/")[0]
    for other, row in sorted(doc["corpora"].items()):
        if other == name or other.partition("/")[0] != task:
            continue
        r = (row["algorithms"] if variant is None else row.get("variants", {}).get(variant, {})).get(algo)
        if (r and "same_data_as" not in r and r["config"] == config and r["seeds"] == seeds
                and r["eval_episodes"] == episodes
                and all(s.get("dataset_sha256", r["dataset_sha256"]) == about["dataset_sha256"]
                        for s in [r] + r["per_seed"])):
            return {**r, "same_data_as": other}
    return None


def split(part: dict, seeds_per_task: int) -> list[dict]:
    """A part as tasks of at most ``seeds_per_task`` seeds each (0: one task); each seed trains as
    it would in the whole batch (oil_nodes.train), so the merged part is the batched one's."""
    seeds = part["seeds"]
    size = seeds_per_task if seeds_per_task > 0 else len(seeds)
    return [{**part, "seeds": seeds[i:i + size]} for i in range(0, len(seeds), size)]


def curriculum(metrics: dict, points: int = 100) -> dict:
    """COIL's curriculum in brief: how it ended, and the picked trajectories' mean return
    stage by stage (at most ``points`` stages, evenly spread): does it climb the history?"""
    stages = metrics["stages"]
    every = stages[:: max(1, math.ceil(len(stages) / points))]
    return {"stages": len(stages), "stop_reason": metrics["stop_reason"], "pool_left": metrics["pool_size"],
            "return_filter": round(metrics["return_filter"], 2),
            "picked_return": [[s["stage"], s["start_step"], round(float(np.mean(s["picked_returns"])), 1)] for s in every]}


def record_part(path: Path, key: str, behaviour: dict, sha256: str, algo: str, result: dict, meta: dict,
                variant: str | None = None) -> dict:
    """Add one finished part to the results file (two runs may write to it); a variant's
    part goes under the corpus's ``variants[variant][algo]``. Each part keeps the sha256 of
    the dataset it read: a snapshot policy's episodes rebuilt on another machine may differ in
    their floats' last digits (hopper expert_random_4: a best-1 % return 0.01 apart), so the
    row's sha256 is only that of its latest part."""
    result = {**result, "dataset_sha256": sha256}

    def change(doc: dict) -> None:
        row = doc["corpora"].setdefault(key, {"algorithms": {}})
        row["behaviour"], row["dataset_sha256"] = behaviour, sha256
        if variant is None:
            row["algorithms"][algo] = result
            row["algorithms"] = {a: row["algorithms"][a] for a in ALGOS if a in row["algorithms"]}
        else:
            row.setdefault("variants", {}).setdefault(variant, {})[algo] = result
        doc.update(meta)
        write_table(doc, path.with_suffix(".md"))

    return update_results(path, change, {"benchmark": "paper", "corpora": {}})


def write_table(doc: dict, path: Path) -> None:
    rows = ["| task / corpus | data mean | data best 1% | " + " | ".join(ALGOS) + " | paper |",
            "|---|---|---|" + "---|" * len(ALGOS) + "---|"]
    missing: dict[str, list[str]] = {}  # why -> the parts it holds back
    names = sorted(set(doc["corpora"]) | {f"{t}/{c}" for t, c in TABLE_ROWS})
    for name in names:
        row = doc["corpora"].get(name, {"algorithms": {}})
        called_for = TABLE_ROWS.get(tuple(name.split("/")), ())
        cells = []
        for algo in ALGOS:
            r = row["algorithms"].get(algo)
            if r:
                n = len(r["seeds"])
                few = f", {n} seed{'s' if n > 1 else ''}" if n < 5 else ""
                if few and algo in called_for:
                    missing.setdefault(FEWER_SEEDS, []).append(f"{name} {algo}")
                twin = f", as {r['same_data_as'].partition('/')[2]}" if "same_data_as" in r else ""
                cells.append(f"{r['return_mean']:.0f} ± {r['return_std']:.0f} ({r['normalized_mean']:.1f}{few}{twin})")
            else:
                cells.append("not run" if algo in called_for else "")
                if algo in called_for:
                    why = NOT_RUN_WHY.get(tuple(name.split("/")), WAITING)
                    missing.setdefault(why, []).append(f"{name} {algo}")
        paper = PAPER.get(name)
        ref = (f"{paper['source']}: BC {paper['bc'][0]:.0f}, COIL {paper['coil'][0]:.0f}, "
               f"behaviour {paper['behaviour']:.0f}"
               + (f", best 1% {paper['best_1pct']:.0f}" if "best_1pct" in paper else "")
               + f", expert {paper['expert']:.0f}") if paper else NOT_IN_PAPER.get(name.partition("/")[2], "")
        b = row.get("behaviour")
        data = (f"{b['return_mean']:.0f} ({b['normalized_mean']:.1f}) | "
                f"{b['return_best_1pct']:.0f} ({b['normalized_best_1pct']:.1f})") if b else "not built | not built"
        rows.append(f"| {name} | {data} | " + " | ".join(cells) + f" | {ref} |")
    rows += ["", "Raw return, mean ± std over 5 seeds unless marked (D4RL-normalized mean in brackets), each seed "
             f"scored on {EVAL_EPISODES} held-out episodes. Budgets and per-seed scores: paper.json. "
             "DWBC's own Setting-1 numbers are in its paper (arXiv 2207.10050, Table 1) only."]
    if missing:
        def hours(n: int) -> str:  # what the waiting parts cost at PART_MINUTES each
            return f"; at {PART_MINUTES[0]} to {PART_MINUTES[1]} minutes of one core a part, " \
                   f"{n * PART_MINUTES[0] / 60:.0f} to {n * PART_MINUTES[1] / 60:.0f} core-hours"
        rows += ["", "Not run, and why:", ""] + [
            f"- {why} ({len(parts)} parts{hours(len(parts)) if why in (WAITING, FEWER_SEEDS) else ''}): {', '.join(parts)}"
            for why, parts in missing.items()]
    variants = [(name, f"{variant} / {algo}", r) for name, row in sorted(doc["corpora"].items())
                for variant, parts in sorted(row.get("variants", {}).items()) for algo, r in parts.items()]
    if variants:
        rows += ["", "Variants (options over the budget, beside the defaults above; per seed in paper.json):", "",
                 "| task / corpus | variant / algorithm | options | return | per seed |", "|---|---|---|---|---|"]
        rows += [f"| {name} | {label} | {json.dumps(r['options'])} | {r['return_mean']:.0f} ± {r['return_std']:.0f} "
                 f"({r['normalized_mean']:.1f}) | {', '.join(str(round(p['return'])) for p in r['per_seed'])} |"
                 for name, label, r in variants]
    write_text(path, "\n".join(rows) + "\n")  # whole or not at all, as paper.json


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    ap.add_argument("--corpora", nargs="+", default=list(PLAN), choices=list(PLAN))
    ap.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    ap.add_argument("--seeds", type=int, help="seeds 0..N-1 of each part (default 5; --quick: 1)")
    ap.add_argument("--jobs", type=int, default=1, help="parts trained in parallel (one torch thread each)")
    ap.add_argument("--dwbc-steps", type=int, default=100_000,
                    help="DWBC's gradient steps (every recorded part's 1e5; the code's is 5e5)")
    ap.add_argument("--corpora-dir", type=Path, default=REPO / "out" / "corpora", help="where make corpora wrote them")
    ap.add_argument("--out", type=Path, default=RESULTS / "paper.json")
    ap.add_argument("--quick", action="store_true", help="tiny budgets, one seed, two episodes (what the tests run)")
    ap.add_argument("--force", action="store_true", help="rerun parts that are done")
    ap.add_argument("--variant", help="record the run apart under this name (with --config)")
    ap.add_argument("--config", type=json.loads, default={}, help="JSON options over every algorithm's budget")
    ap.add_argument("--device", default="cpu", help="training device (cuda: each part asks its cluster for a GPU)")
    ap.add_argument("--cluster", help=CLUSTER_HELP)
    ap.add_argument("--table", action="store_true", help="rewrite the table (paper.md) from --out only")
    ap.add_argument("--progress-every", type=float, default=300.0,
                    help="seconds between a training part's progress lines on stderr")
    ap.add_argument("--seeds-per-task", type=int, default=0,
                    help="split each part's seeds into tasks of this many (0: one batched task per part); on a "
                         "cluster, 1 lets one part's seeds train on as many nodes")
    args = ap.parse_args(argv)
    if bool(args.variant) != bool(args.config):
        ap.error("--variant and --config go together: a run with other options is recorded apart, by name")
    if args.table:
        write_table(json.loads(args.out.read_text()), args.out.with_suffix(".md"))
        return 0
    seeds = list(range(args.seeds or (1 if args.quick else 5)))
    episodes = 2 if args.quick else EVAL_EPISODES
    doc = json.loads(args.out.read_text()) if args.out.is_file() else {"benchmark": "paper", "corpora": {}}
    parts, skipped, copied = [], 0, 0
    meta = {"quick": args.quick, "eval_seeds": [EVAL_SEED0, EVAL_SEED0 + episodes - 1], "paper": PAPER}
    for task_name in args.tasks:
        task = make_task(task_name)
        for corpus in args.corpora:
            path = args.corpora_dir / f"{task_name}_{corpus}.oilds"
            if not path.exists():
                print(f"  {task_name}/{corpus}: no dataset at {path} (make corpora TASKS={task_name}); skipped",
                      file=sys.stderr)
                continue
            name = f"{task_name}/{corpus}"
            row = doc["corpora"].get(name, {"algorithms": {}})
            done_parts = row["algorithms"] if args.variant is None else row.get("variants", {}).get(args.variant, {})
            dataset = Dataset.load(path)
            about = {"behaviour": behaviour(task, dataset), "dataset_sha256": dataset.sha256}
            for algo in PLAN[corpus] if args.variant is None else ALGOS:  # a variant may try any algorithm
                if algo not in args.algos:
                    continue
                done = done_parts.get(algo)
                if done and done["seeds"] == seeds and not args.force:
                    skipped += 1
                    continue
                base = budget(task_name, corpus, algo, args.dwbc_steps, args.quick)
                earlier = [] if args.force else topped_up(done, seeds, {**base, **args.config}, row, about)
                defaults = row["algorithms"].get(algo)
                if args.variant and defaults and not defaults_budget_matches(defaults, base, args.config):
                    ap.error(f"{name} {algo}: the defaults' part ran on {defaults['config']}, this variant's budget is "
                             f"{base}: a variant is compared at the same budget (or name the budget in --config)")
                twin = None if args.force else same_data_part(doc, name, algo, args.variant, {**base, **args.config},
                                                               about, seeds, episodes)
                if twin:
                    record_part(args.out, name, about["behaviour"], about["dataset_sha256"], algo, twin, meta,
                                args.variant)
                    print(f"  {name} {algo}: copied from {twin['same_data_as']}, the same data (labels apart) at "
                          f"this budget", file=sys.stderr)
                    copied += 1
                    continue
                if earlier:
                    print(f"  {name} {algo}: seeds {done['seeds']} done before at this budget on this corpus; "
                          f"training seeds {seeds[len(earlier):]} beside them", file=sys.stderr)
                parts.append({**about, "key": name, "task": task_name, "algo": algo, "earlier": earlier,
                              "earlier_train_s": done["train_s"] if earlier else 0.0,
                              "seeds": seeds[len(earlier):], "episodes": episodes,
                              "config": {**base, **args.config},
                              "options": args.config, "device": args.device, "progress_every_s": args.progress_every,
                              "dataset": str(path), "out": f"{task_name}_{corpus}_{algo}_{{seed}}.safetensors"})
    print(f"paper_bench: {len(parts)} part(s) to run, {skipped} done before, {copied} copied", file=sys.stderr,
          flush=True)
    # The trained checkpoints stay there (a few MB a part), for dwbc_weights.py and the like.
    work = Path(tempfile.mkdtemp(prefix="oil_paper_bench_")) if parts else None
    for p in parts:
        p["out"] = str(work / p["out"])
    t0 = time.monotonic()
    # --jobs 1 trains in a worker process too (it dies with this run: die_with_parent).
    with connect(args.cluster if parts else "local", max(1, args.jobs), initializer=die_with_parent,
                 ship=[Path(__file__).parent], inline=False) as backend:  # nothing to run: no cluster to reach
        futures = {backend.submit(run_part, chunk, gpus=gpus_for(args.device)): (k, chunk)
                   for k, p in enumerate(parts) for chunk in split(p, args.seeds_per_task)}
        chunks: dict[int, list[dict]] = {}
        i = 0
        for future in backend.as_completed(futures):
            k, chunk = futures[future]
            chunks.setdefault(k, []).append(backend.result(future))
            p = parts[k]
            if sum(len(c["seeds"]) for c in chunks[k]) < len(p["seeds"]):
                continue  # the part's other seeds are still training
            done = sorted(chunks.pop(k), key=lambda c: p["seeds"].index(c["seeds"][0]))
            fresh = [s for c in done for s in c["per_seed"]]
            if p["earlier"]:  # seeds of two runs: each names the dataset it read
                fresh = [{"dataset_sha256": p["dataset_sha256"], **s} for s in fresh]
            r = summary(p, p["earlier"] + fresh,
                        sum(c["train_s"] for c in done) + p["earlier_train_s"])
            i += 1
            # every finished part at once: a stopped run loses at most the parts running
            record_part(args.out, p["key"], p["behaviour"], p["dataset_sha256"], p["algo"], r, meta, args.variant)
            print(f"  [{i}/{len(parts)}] {p['key']:<28} {p['algo']:<9} return {r['return_mean']:.1f} ± "
                  f"{r['return_std']:.1f} (normalized {r['normalized_mean']:.1f}), {r['train_s']:.0f} s",
                  file=sys.stderr, flush=True)
    print(json.dumps({"benchmark": "paper", "parts_run": len(parts), "parts_skipped": skipped, "parts_copied": copied,
                      "wall_s": round(time.monotonic() - t0, 1), "out": str(args.out),
                      **({"checkpoints": str(work)} if parts else {})}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
