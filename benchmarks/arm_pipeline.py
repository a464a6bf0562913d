#!/usr/bin/env python3
"""The whole pipeline on the arm (task panda_push, the Franka Panda pushing a block), and
the algorithms' success rates over seeds.

1. Record the corpora over DDS (``collect``: sim_bridge, the graded demonstrators and a
   recorder as separate processes): the mixed corpus (a few labelled expert episodes,
   DWBC's setting) and the learning-history one (COIL's), ``--scale`` times the bundled
   plan, into ``<out>/bags`` (mcap). ``--bags DIR`` takes recorded ones instead.
2. Ingest each through the task spec (config/panda_push.yaml).
3. Train, every seed of ``--seeds`` batched in one run: BC on all the mixed data, DWBC
   on the mixed data, BC on its expert-labelled episodes, COIL on the history corpus.
4. Serve each checkpoint through ``policy_server`` in closed loop over ROS against
   ``sim_bridge`` (its commands are trajectory_msgs/JointTrajectory), ``--episodes``
   held-out seeds per checkpoint; success = the episode ended on success (the task
   terminates only then), beside the normalized return.
5. Rank the checkpoints offline, as ``rank`` does, with the first seed's DWBC as the
   judge on the mixed corpus's expert-labelled episodes: each criterion's Spearman and
   top-pick regret against the closed-loop success rate (and the normalized return).

Writes benchmarks/results/arm_pipeline.json and prints it as one JSON line.

    python benchmarks/arm_pipeline.py [--quick] [--scale 40] [--steps 10000] [--seeds 0 1 2] [--episodes 20]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from common import RESULTS as RESULTS_DIR, closed_loop, emit, ros_environment
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest
from oil_nodes.nodes.collect import collect
from oil_nodes.ranking import Candidate, OfflineScorer, compare
from oil_nodes.sim.corpora import plan
from oil_nodes.sim.tasks import config_path
from oil_nodes.train import train

TASK = "panda_push"
REPO = Path(__file__).resolve().parent.parent
RESULTS = RESULTS_DIR / "arm_pipeline.json"
EVAL_SEED0 = 7000  # held out: apart from the corpora's seeds


def say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def corpora(out: Path, scale: int, bags: Path | None) -> dict[str, Path]:
    """corpus -> dataset path (recorded over DDS unless ``bags`` holds them)."""
    datasets = {}
    for corpus in ("mixed", "history"):
        name = f"{TASK}_{corpus}"
        if bags is None:
            say(f"recording {name} (scale {scale}) over DDS")
            collect(TASK, plan(TASK, corpus, scale), out / "bags", name, ("mcap",), log=say)
            bag = out / "bags" / f"{name}_mcap"
        else:
            bag = bags / f"{name}_mcap"
        datasets[corpus] = out / f"{name}.oilds"
        ingest([bag], config_path(TASK), datasets[corpus])
    return datasets


def offline_ranking(dataset: Path, judge: str, checkpoints: dict[str, str], scores: dict[str, dict]) -> dict:
    """compare()'s figures (Spearman, Kendall, regret, top pick per criterion) against the closed-loop
    success rate and against the normalized return."""
    scorer = OfflineScorer(Checkpoint.load(judge), Dataset.load(dataset))
    offline = {label: scorer.scores(Checkpoint.load(path)) for label, path in checkpoints.items()}
    out = {"judge": Path(judge).name, "episodes_scored_on": scorer.episodes}
    for against in ("success_rate", "normalized"):
        candidates = [Candidate(label, checkpoints[label], offline[label], float(scores[label][against]))
                      for label in checkpoints]
        out[f"against_{against}"] = {k: {m: (round(v, 3) if isinstance(v, float) else v) for m, v in row.items()}
                                     for k, row in compare(candidates).items()}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="scale 1, tiny budgets, one seed, 3 episodes")
    ap.add_argument("--scale", type=int, default=40, help="the bundled plan times this: 80 labelled expert episodes at 40")
    ap.add_argument("--bags", type=Path, help="recorded corpora (<task>_<corpus>_mcap) instead of recording")
    ap.add_argument("--steps", type=int, default=10000, help="gradient steps of BC and DWBC")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=20, help="closed-loop episodes per checkpoint")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "arm")
    ap.add_argument("--results", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    if args.quick:
        args.scale, args.steps, args.seeds, args.episodes = 1, 300, [0], 3
    ros_environment()
    t0 = time.perf_counter()
    (args.out / "logs").mkdir(parents=True, exist_ok=True)
    datasets = corpora(args.out, args.scale, args.bags)
    coil = {"pretrain_steps": args.steps // 5, "loops_per_trajectory": max(5, args.steps // 100)}
    runs = [("BC-all", "bc", "mixed", {"steps": args.steps}), ("DWBC", "dwbc", "mixed", {"steps": args.steps}),
            ("BC-expert", "bc_expert", "mixed", {"steps": args.steps}), ("COIL", "coil", "history", coil)]
    checkpoints = {}
    for label, algorithm, corpus, config in runs:
        say(f"training {label} on {corpus}, seeds {args.seeds}")
        result = train(datasets[corpus], algorithm, args.out / "policies" / f"{algorithm}_{corpus}.safetensors",
                       config, seeds=args.seeds)
        for seed, checkpoint in zip(result["seeds"], result["checkpoints"]):
            checkpoints[f"{label} seed {seed}"] = str(checkpoint)
    say(f"closed loop over ROS, {args.episodes} held-out seeds per checkpoint")
    scores = closed_loop(TASK, checkpoints, args.episodes, args.out / "logs", EVAL_SEED0, say)
    by_algorithm = {}
    for label, *_ in runs:
        rates = [scores[f"{label} seed {s}"]["success_rate"] for s in args.seeds]
        by_algorithm[label] = {"success_rate_mean": round(float(np.mean(rates)), 3),
                               "success_rate_std": round(float(np.std(rates)), 3), "per_seed": rates}
    say("ranking the checkpoints offline (DWBC's discriminator as the judge)")
    ranking = offline_ranking(datasets["mixed"], checkpoints[f"DWBC seed {args.seeds[0]}"], checkpoints, scores)
    record = {"benchmark": "arm_pipeline", "task": TASK, "quick": args.quick, "scale": args.scale,
              "steps": args.steps, "seeds": args.seeds, "episodes": args.episodes,
              "algorithms": by_algorithm, "checkpoints": scores, "ranking": ranking,
              "wall_s": round(time.perf_counter() - t0, 1)}
    emit(record, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
