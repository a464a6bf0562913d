"""make demo: the whole pipeline, from the bundled bags to a ranked, evaluated policy.

1. Ingest the reacher's mixed-quality bags (30 episodes, a few labelled expert).
2. Train the candidate set: BC on all data, COIL and DWBC, with the variants a
   user ends up with (BC on expert data and on the top 10%, BCND, COIL stages,
   DWBC at several steps, two seeds). The two seeds of an algorithm train as
   one batched run, and the runs share two worker processes (one per core).
3. Start sim_bridge and policy_server as separate processes; for each
   candidate, swap it into the running policy_server (~/load) and score it in
   closed loop over ROS (sim_bridge's evaluate action).
4. Rank the candidates offline with DWBC's discriminator, and with expert
   NLL and action MSE beside it, against the closed-loop scores.
5. Write a report (markdown and PNG plots) and print the summary table.

Every number comes from this run.

    python scripts/demo.py [--quick] [--out out/demo]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor

from oil_nodes import procs
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import format_report, ingest
from oil_nodes.nodes.clients import SimClient
from oil_nodes.ranking import (
    FULL_BUDGET,
    HEADINGS,
    QUICK_BUDGET,
    OfflineScorer,
    compare,
    criteria_table,
    pick,
    ranking_criterion,
    table,
    train_candidates,
)
from oil_nodes.sim import make_task
from oil_nodes.sim.tasks import config_path

REPO = Path(__file__).resolve().parent.parent
TASK = "reacher"
EVAL_SEED0 = 7000  # held out: apart from the bags' seeds and the benchmarks'
T0 = time.perf_counter()


def say(text: str) -> None:
    print(f"[{time.perf_counter() - T0:6.1f} s] {text}", flush=True)


def closed_loop_over_ros(candidates, episodes: int, logs: Path) -> None:
    """sim_bridge + policy_server processes; each candidate swapped in through ~/load, then evaluated."""
    sim = procs.start("sim_bridge", {"task": TASK, "mode": "lockstep"}, logs / "sim_bridge.log")
    server = procs.start("policy_server", {"checkpoint": candidates[0].checkpoint, "use_sim_time": True},
                         logs / "policy_server.log")
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("demo", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        client = SimClient(node, executor)
        client.wait_ready(60.0)
        for i, c in enumerate(candidates, start=1):
            try:
                c.closed_loop = float(client.score_checkpoint(c.checkpoint, episodes, EVAL_SEED0))
            except RuntimeError as exc:
                raise RuntimeError(f"{c.name}: {exc} (logs in {logs})") from None
            say(f"  [{i}/{len(candidates)}] {c.name:<38} closed loop over ROS: {c.closed_loop:6.1f}")
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        procs.stop(server, sim)


def behaviour(ds: Dataset) -> dict:
    task = make_task(TASK)
    scores = np.array([task.normalized_score(float(e.episode_return)) for e in ds.episodes])
    expert = np.array([s for s, e in zip(scores, ds.episodes) if e.label == "expert"])
    return {"mean": float(scores.mean()), "best": float(scores.max()),
            "expert": float(expert.mean()) if len(expert) else math.nan}


def plots(out: Path, curves: dict, candidates, data: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    finals = ("BC-all seed 0 final", "COIL seed 0 final", "DWBC seed 0 final")
    fig, axes = plt.subplots(1, len(finals), figsize=(10, 3.2))
    for ax, name in zip(axes, finals):  # one panel each: the losses have different scales
        history = [p for p in curves.get(name, []) if p.get("losses")]
        for key in (history[-1]["losses"] if history else []):
            ax.plot([p["step"] for p in history], [p["losses"].get(key, math.nan) for p in history], label=key)
        ax.set_title(name.replace(" final", ""), fontsize=9)
        ax.set_xlabel("gradient step", fontsize=8)
        ax.legend(fontsize=7)
    fig.suptitle("Training curves (losses)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "training_curves.png", dpi=110)
    plt.close(fig)
    names.append("training_curves.png")

    order = sorted(candidates, key=lambda c: -c.closed_loop)
    fig, ax = plt.subplots(figsize=(7, 0.3 * len(order) + 1.5))
    ax.barh([c.name for c in order][::-1], [c.closed_loop for c in order][::-1], color="tab:blue")
    for label, value, style in (("data mean", data["mean"], "--"), ("expert episodes", data["expert"], ":"),
                                ("best episode", data["best"], "-.")):
        ax.axvline(value, color="k", linestyle=style, linewidth=1, label=f"{label} {value:.1f}")
    ax.set_xlabel("normalized score (closed loop over ROS; 100 = expert reference)")
    ax.legend(fontsize=7, loc="lower right")
    ax.tick_params(axis="y", labelsize=7)
    fig.tight_layout()
    fig.savefig(out / "closed_loop.png", dpi=110)
    plt.close(fig)
    names.append("closed_loop.png")

    # The criterion `rank` ranks by first, then the others it is compared with.
    ranked_by = ranking_criterion(candidates)
    shown = [(ranked_by, f"{HEADINGS[ranked_by]} (rank's criterion)"),
             ("dwbc_discriminator", "DWBC discriminator (mean d)"), ("expert_nll", "expert log-likelihood"),
             ("action_mse", "-action MSE")]
    fig, axes = plt.subplots(1, len(shown), figsize=(13, 3.2))
    closed = [c.closed_loop for c in candidates]
    for ax, (key, label) in zip(axes, shown):
        ax.scatter([c.offline[key] for c in candidates], closed, s=14)
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel("closed-loop score", fontsize=8)
        if key == "expert_nll":
            ax.set_xscale("symlog")
    fig.suptitle("Offline score against closed-loop score", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "ranking.png", dpi=110)
    plt.close(fig)
    names.append("ranking.png")
    return names


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny training budgets and 3 episodes (what the tests run)")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "demo")
    args = ap.parse_args()
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))
    out = args.out
    (out / "logs").mkdir(parents=True, exist_ok=True)
    episodes = 3 if args.quick else 20

    say(f"1/5 ingest bags/{TASK}_mixed_mcap")
    dataset_path = out / f"{TASK}_mixed.oilds"
    report = ingest([REPO / "bags" / f"{TASK}_mixed_mcap"], config_path(TASK), dataset_path)
    print("    " + format_report(report).replace("\n", "\n    "))
    ds = Dataset.load(dataset_path)
    data = behaviour(ds)
    say(f"    behaviour in the data (normalized): mean {data['mean']:.1f}, expert-labelled episodes "
        f"{data['expert']:.1f}, best episode {data['best']:.1f}")

    say("2/5 train the candidates (BC, COIL, DWBC and variants)")
    curves: dict = {}
    t_train = time.perf_counter()
    candidates, judge = train_candidates(dataset_path, out / "policies", QUICK_BUDGET if args.quick else FULL_BUDGET,
                                         lambda text: say("    " + text), curves)
    train_s = time.perf_counter() - t_train
    say(f"    {len(candidates)} candidates in {train_s:.0f} s")

    say(f"3/5 closed loop over ROS: sim_bridge + policy_server processes, {episodes} held-out seeds each")
    closed_loop_over_ros(candidates, episodes, out / "logs")

    say("4/5 rank offline (judge: the discriminator of DWBC seed 0) against the closed-loop scores")
    scorer = OfflineScorer(Checkpoint.load(judge), ds)
    for c in candidates:
        c.offline, c.by_episode = scorer.scores_by_episode(Checkpoint.load(c.checkpoint))
    criteria = compare(candidates)
    chosen = pick(candidates)
    chosen_closed = next(c.closed_loop for c in candidates if c.name == chosen.name)

    say("5/5 report")
    figures = plots(out, curves, candidates, data)
    crit_table = criteria_table(criteria)
    best = max(candidates, key=lambda c: c.closed_loop)
    answer = (f"{chosen.describe()}. In closed loop it scored {chosen_closed:.1f}, "
              f"{best.closed_loop - chosen_closed:.1f} below the best.")
    total_s = time.perf_counter() - T0
    summary = table(candidates)
    (out / "report.md").write_text(f"""# oil demo: {TASK}, mixed-quality bags

Run {time.strftime('%Y-%m-%d %H:%M')} ({'quick' if args.quick else 'full'}), {total_s / 60:.1f} minutes in all.

Data: {ds.num_episodes} episodes, {len(ds)} transitions; normalized score of the behaviour in the data:
mean {data['mean']:.1f}, expert-labelled episodes {data['expert']:.1f}, best episode {data['best']:.1f}.

{len(candidates)} candidates trained in {train_s:.0f} s, each scored in closed loop over ROS (sim_bridge and
policy_server as separate processes, the policy swapped in through `~/load`) on {episodes} held-out seeds.
Best in closed loop: **{best.name}**, {best.closed_loop:.1f}.

rank's answer, offline: {answer}

## Candidates

{summary}

## Offline ranking against closed loop

Judge: the discriminator of DWBC seed 0, on the expert-labelled transitions. Regret: the best closed-loop
score minus that of the criterion's top pick.

{crit_table}

![training curves](training_curves.png)

![closed loop](closed_loop.png)

![ranking](ranking.png)
""")
    print()
    print(summary)
    print()
    print(crit_table)
    print("\n" + answer)
    print(f"\nreport: {out / 'report.md'} (plots: {', '.join(figures)}); logs in {out / 'logs'}")
    say(f"done in {total_s / 60:.1f} minutes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
