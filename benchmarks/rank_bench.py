#!/usr/bin/env python3
"""Offline policy ranking: the DWBC discriminator against expert NLL, action MSE and FQE.

For each task's corpus with expert-labelled episodes: train the candidate set
of oil_nodes.ranking.train_candidates (BC variants, COIL stages, DWBC at
several training steps, several seeds), score every candidate offline by each
criterion (the judge is DWBC seed 0's discriminator), evaluate it in closed
loop (in-process MuJoCo, the sim_bridge's physics; the policy_server tests
show ROS gives the same) on held-out seeds, and report per criterion the
Spearman and Kendall rank correlation with the closed-loop scores and the
regret of its top pick; and rank's answer (``ranking.pick``): the candidate it
picks by its criterion (d on own actions, with FQE their rank average), the
pick's confidence and its regret.

Two settings:

* the bundled corpora (reacher, inverted_double_pendulum; ``mixed`` bags):
  every expert episode is trained on and scored on, as in the seed;
* the locomotion corpora (``--locomotion``; ``expert_random_7`` of ``make
  corpora``, DWBC's Setting 1 with 7 labelled experts): the last 3 labelled
  experts are held out of every candidate's and the judge's training (so they
  learn from 4, as DWBC's X = 60 setting) and ranking scores on those 3; FQE
  (``oil_nodes.fqe``, one Q network per candidate) runs beside the
  discriminator criteria. 3 seeds of DWBC, BC-all and BC-expert with
  snapshots along training, so that the closed-loop returns spread widely.
  Each task is written to the results file when it finishes, and a task
  already there is skipped (``--force`` reruns it), so two runs with
  different ``--tasks`` can share the file and the two cores.

Writes benchmarks/results/ranking.json (printed as one JSON line) and
ranking.md (the tables). ``--recompare`` recomputes the criteria's figures, the
rank average and the pick from the scores already recorded there, training
nothing (a pick's confidence needs the per-episode scores of a run: it is
recorded only by one).

    python benchmarks/rank_bench.py [--quick] [--out PATH]
    python benchmarks/rank_bench.py --locomotion [--tasks hopper walker2d ...] [--workers 2]
    python benchmarks/rank_bench.py --recompare
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

from scipy import stats

from common import RESULTS, update_results
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.compute import CLUSTER_HELP, LocalBackend, connect
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest
from oil_nodes.ranking import (
    FQE_CRITERION,
    FULL_BUDGET,
    QUICK_BUDGET,
    Candidate,
    add_rank_average,
    compare,
    criteria_table,
    pick,
    rank,
    ranking_criterion,
    table,
    train_candidates,
)
from oil_nodes.sim import evaluate, make_task
from oil_nodes.sim.tasks import config_path

REPO = Path(__file__).resolve().parents[1]
EVAL_SEED0 = 6000  # apart from the corpora's, the references' and algo_bench's seeds
EVAL_EPISODES = {"reacher": 20, "inverted_double_pendulum": 10}
LOCOMOTION = ("hopper", "walker2d", "halfcheetah", "ant")
LOCOMOTION_CORPUS, HELD_OUT = "expert_random_7", 3
LOCOMOTION_EPISODES = 10  # of up to 1000 steps
FQE_STEPS = 10_000
# Short runs (the papers' budgets are for the tables, paper_bench): candidates should spread.
LOCOMOTION_BUDGET = {"bc_steps": 20_000, "dwbc_steps": 30_000, "seeds": [0, 1, 2], "bc_expert_snapshot": True,
                     "snapshot_every_seed": True,
                     "coil": {"num_trajectories": 2, "loops_per_trajectory": 100, "max_stages": 40},
                     "coil_snapshot_every": 10, "bcnd": {"members": 5, "iterations": 2, "steps_per_iteration": 5_000}}


def closed_loop_score(simulator: tuple, checkpoint: str) -> float:
    """One candidate in closed loop on the held-out seeds (the same seeds for every candidate,
    wherever it runs), in a simulator worker that keeps its task between candidates."""
    task, episodes = simulator
    return evaluate(task, Checkpoint.load(checkpoint).act, range(EVAL_SEED0, EVAL_SEED0 + episodes)).normalized_score


def evaluation_task(task_name: str, episodes: int) -> tuple:
    return make_task(task_name), episodes


def score(task_name: str, dataset_path: Path, candidates: list, judge: str, episodes: int, fqe_steps: int,
          log, backend=None) -> dict:
    """Every criterion (FQE beside) and the closed loop for each candidate (``ranking.rank``, on
    the judge's held-out experts if any); the figures. A Ray ``backend`` runs the closed-loop
    evaluations on simulator actors (locally: one after the other, in this process)."""
    evaluator = backend if backend is not None and backend.name != "local" else LocalBackend(1)
    t0, offline_s, closed = time.perf_counter(), [], {}

    def closed_loop(c) -> float:  # rank() calls it once every offline score is in
        if not offline_s:
            offline_s.append(time.perf_counter() - t0)
            paths = [x.checkpoint for x in candidates]
            closed.update(zip(paths, evaluator.map_with(evaluation_task, (task_name, episodes), closed_loop_score,
                                                        paths)))
        return closed[c.checkpoint]

    candidates, criteria, scored_on = rank(
        dataset_path, judge, [c.checkpoint for c in candidates], closed_loop,
        progress=lambda i, c: log(f"{c.name}: closed loop {c.closed_loop:.1f}"), fqe_steps=fqe_steps,
        names=[c.name for c in candidates], fqe_progress=lambda i, n: log(f"FQE step {i}/{n}") if i % 2000 == 0 else None)
    nll = [c.offline["expert_nll"] for c in candidates]
    # Does d see more than expert NLL does? Its rank agreement with it, per discriminator criterion.
    agreement = {k: float(stats.spearmanr([c.offline[k] for c in candidates], nll).statistic)
                 for k in ("dwbc_discriminator", "dwbc_logit", "dwbc_own_actions")}
    chosen = asdict(pick(candidates))
    return {"candidates": len(candidates), "episodes": episodes, "judge": "DWBC seed 0 final",
            "scored_on_episodes": scored_on, "fqe": {"steps": fqe_steps, "offline_seconds": round(offline_s[0], 1)},
            "criteria": criteria, "pick": {**chosen, **pick_regret(candidates, chosen["name"])},
            "spearman_with_expert_nll": agreement,
            "scores": {c.name: {"closed_loop": c.closed_loop, **c.offline} for c in candidates},
            "table": table(candidates)}


def pick_regret(candidates: list[Candidate], name: str) -> dict:
    chosen = next(c for c in candidates if c.name == name)
    return {"closed_loop": chosen.closed_loop, "regret": max(c.closed_loop for c in candidates) - chosen.closed_loop}


def recompare(figures: dict) -> dict:
    """A recorded task's criteria, rank average and pick, from its recorded scores."""
    candidates = [Candidate(name, "", {k: v for k, v in s.items() if k != "closed_loop"}, s["closed_loop"])
                  for name, s in figures["scores"].items()]
    if FQE_CRITERION in candidates[0].offline:
        add_rank_average(candidates)
    criterion = ranking_criterion(candidates)
    top = max(candidates, key=lambda c: c.offline[criterion])
    recorded = figures.get("pick", {})
    if recorded.get("name") == top.name and recorded.get("confidence") is not None:  # from the run itself
        chosen = recorded
    else:
        chosen = {"name": top.name, "criterion": criterion, "confidence": None,
                  "note": "confidence not recorded: the run before picks had no per-episode scores; rerun the task"}
    return {**figures, "criteria": compare(candidates), "table": table(candidates),
            "pick": {**chosen, **pick_regret(candidates, top.name)},
            "scores": {c.name: {"closed_loop": c.closed_loop, **c.offline} for c in candidates}}


def rank_task(task_name: str, quick: bool, work: Path, workers: int, backend=None) -> dict:
    """A bundled corpus: every expert episode trained on and scored on, as in the seed."""
    t0 = time.perf_counter()
    dataset_path = work / f"{task_name}_mixed.oilds"
    ingest([REPO / "bags" / f"{task_name}_mixed_mcap"], config_path(task_name), dataset_path)
    log = lambda text: print(f"  {task_name}: {text}", file=sys.stderr, flush=True)  # noqa: E731
    candidates, judge = train_candidates(dataset_path, work / task_name, QUICK_BUDGET if quick else FULL_BUDGET, log,
                                         workers=workers, backend=backend)
    figures = score(task_name, dataset_path, candidates, judge, 3 if quick else EVAL_EPISODES[task_name],
                    200 if quick else FQE_STEPS, log, backend)
    return {"corpus": "mixed", **figures, "seconds": round(time.perf_counter() - t0, 1)}


def rank_locomotion(task_name: str, corpora: Path, work: Path, workers: int, backend=None) -> dict:
    """A locomotion task: candidates and judge trained with the last HELD_OUT labelled experts
    held out, and ranked on those."""
    t0 = time.perf_counter()
    dataset_path = corpora / f"{task_name}_{LOCOMOTION_CORPUS}.oilds"
    dataset = Dataset.load(dataset_path)
    experts = [i for i, label in enumerate(dataset.labels()) if label == "expert"]
    holdout = experts[-HELD_OUT:]
    log = lambda text: print(f"  {task_name}: {text}", file=sys.stderr, flush=True)  # noqa: E731
    log(f"{len(experts)} labelled experts, {holdout} held out; training the candidates")
    candidates, judge = train_candidates(dataset_path, work / task_name, LOCOMOTION_BUDGET, log, workers=workers,
                                         holdout=holdout, backend=backend)
    figures = score(task_name, dataset_path, candidates, judge, LOCOMOTION_EPISODES, FQE_STEPS, log, backend)
    return {"corpus": LOCOMOTION_CORPUS, "budget": LOCOMOTION_BUDGET, "holdout_episodes": holdout, **figures,
            "seconds": round(time.perf_counter() - t0, 1)}


def write_tables(doc: dict, path: Path) -> None:
    parts = []
    for name, f in doc["tasks"].items():
        held = f", episodes {f['holdout_episodes']} held out" if f.get("holdout_episodes") else ""
        p = f.get("pick")
        confidence = f"confidence {p['confidence']:.0%}" if p and p.get("confidence") is not None else \
            "confidence not recorded"
        answer = (f"\n\nrank's pick, by {p['criterion']}: {p['name']} ({confidence}), closed loop "
                  f"{p['closed_loop']:.1f}, regret {p['regret']:.1f}") if p else ""
        parts.append(f"## {name} ({f.get('corpus', 'mixed')} corpus{held})\n\n{f.get('table', '(table not kept)')}\n\n"
                     f"{criteria_table(f['criteria'])}{answer}")
    path.write_text("\n\n".join(parts) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the reacher only, tiny budgets (what the tests run)")
    ap.add_argument("--locomotion", action="store_true", help="the locomotion corpora (make corpora) instead")
    ap.add_argument("--tasks", nargs="+", choices=LOCOMOTION, default=list(LOCOMOTION), help="with --locomotion")
    ap.add_argument("--workers", type=int, default=2, help="training processes")
    ap.add_argument("--force", action="store_true", help="rerun locomotion tasks already in the results")
    ap.add_argument("--corpora-dir", type=Path, default=REPO / "out" / "corpora")
    ap.add_argument("--out", type=Path, default=RESULTS / "ranking.json")
    ap.add_argument("--cluster", help=CLUSTER_HELP)
    ap.add_argument("--recompare", action="store_true", help="recompute the figures from the recorded scores")
    args = ap.parse_args()
    if args.recompare:
        def recompare_all(d: dict) -> None:
            d["tasks"] = {t: recompare(f) for t, f in d["tasks"].items()}
            write_tables(d, args.out.with_suffix(".md"))

        print(json.dumps(update_results(args.out, recompare_all, {"tasks": {}})))
        return 0
    backend = connect(args.cluster, args.workers, ship=[Path(__file__).parent])
    work = Path(tempfile.mkdtemp(prefix="oil_rank_bench_"))
    done = json.loads(args.out.read_text())["tasks"] if args.out.is_file() else {}
    if args.locomotion:
        jobs = [(t, lambda t=t: rank_locomotion(t, args.corpora_dir, work, args.workers, backend)) for t in args.tasks
                if args.force or t not in done]
    else:
        jobs = [(t, lambda t=t: rank_task(t, args.quick, work, args.workers, backend))
                for t in (["reacher"] if args.quick else ["reacher", "inverted_double_pendulum"])]
    doc = {"benchmark": "ranking", "quick": args.quick, "tasks": done}
    for task_name, run in jobs:
        figures = run()

        def change(d: dict, name=task_name, entry=figures) -> None:  # each task as it finishes
            d["tasks"][name] = entry
            d["quick"] = args.quick
            d["cluster"] = backend.describe()
            write_tables(d, args.out.with_suffix(".md"))

        doc = update_results(args.out, change, {"benchmark": "ranking", "quick": args.quick, "tasks": {}})
    backend.close()
    print(json.dumps(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
