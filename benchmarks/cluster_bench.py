#!/usr/bin/env python3
"""The Ray backend against the local process pool, and what a cluster would make of the papers' table.

Four figures, each against a baseline run in this script:

* **overhead**: an algo_bench-like workload (each job trains one algorithm's seeds on a bundled
  corpus and scores them in closed loop: algo_bench's own ``train_and_score``) on the local pool
  of 2 workers and on a Ray cluster of one node with 2 CPUs (``oil_nodes.compute.LocalCluster``,
  started with ``ray start`` on this machine). The cluster's start-up is timed apart and left
  out of the ratio (target: Ray within 10 % of the pool);
* **scaling**: the same workload with 1 and 2 worker processes, on the pool and on Ray (Ray's
  2 workers are two nodes of 1 CPU each, separate processes as on two machines);
* **ingest**: ``--bags`` small bags (one reacher episode each) ingested by one process against
  through Ray (one task per bag, one merge; 2 CPUs; target 1.7x), and the two datasets compared;
* **projection**: the full paper table (4 tasks, every corpus of paper_bench's PLAN, 5 seeds,
  DWBC at 5e5 steps) on 8, 32 and 128 nodes, from the per-part training times measured in
  ``benchmarks/results/paper.json`` (assumptions listed in the output).

Writes benchmarks/results/cluster.json (printed as one JSON line).

    python benchmarks/cluster_bench.py [--quick] [--bags 1000] [--out PATH]
"""

from __future__ import annotations

import argparse
import heapq
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from common import RESULTS, emit
from oil_nodes.compute import LocalBackend, LocalCluster, connect
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest
from oil_nodes.sim.tasks import config_path

REPO = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent


def workload(work: Path, quick: bool) -> list[dict]:
    """algo_bench's jobs on the reacher corpora, at budgets of a few seconds a job."""
    import algo_bench

    steps = 200 if quick else 400
    jobs = []
    for corpus in ("mixed", "history"):
        path = work / f"reacher_{corpus}.oilds"
        ingest([REPO / "bags" / f"reacher_{corpus}_mcap"], config_path("reacher"), path)
        algos = ("bc", "bc_expert", "bc_topk", "dwbc") if corpus == "mixed" else ("bc", "bc_topk")
        for algo in algos:
            config = {"steps": steps, **({"top_percent": 10.0} if algo == "bc_topk" else {})}
            jobs.append(dict(task="reacher", corpus=f"reacher_{corpus}", key=algo, algo=algo, config=config,
                             seeds=[0, 1], episodes=5, dataset=str(path),
                             out=str(work / f"{corpus}_{algo}_{{seed}}.safetensors")))
    assert algo_bench.EVAL_SEED0  # its evaluation seeds, by job: the same wherever a job runs
    return jobs


def timed_map(backend, jobs: list[dict]) -> tuple[float, list]:
    import algo_bench

    t0 = time.perf_counter()
    records = backend.map(algo_bench.train_and_score, jobs)
    return time.perf_counter() - t0, [[r["score"] for r in rs] for rs in records]


def on_cluster(scratch: Path, nodes: int, cpus: int, run) -> tuple[float, object]:
    """Start a LocalCluster, run ``run(backend)`` as a driver connected to it; (start-up s, result)."""
    import os

    t0 = time.perf_counter()
    cluster = LocalCluster(scratch, nodes=nodes, cpus=cpus, token=scratch.parent / "auth_token")
    try:
        startup = time.perf_counter() - t0
        os.environ["RAY_AUTH_TOKEN_PATH"] = cluster.env["RAY_AUTH_TOKEN_PATH"]
        with connect(cluster.address, ship=[HERE]) as backend:
            return startup, run(backend)
    finally:
        cluster.stop()


def small_bags(folder: Path, n: int, distinct: int = 20) -> list[Path]:
    """``n`` one-episode reacher bags: ``distinct`` written by the corpora writer, copied round."""
    from oil_nodes.nodes.corpora import write_bag
    from oil_nodes.sim.corpora import PlannedEpisode

    made = []
    for i in range(min(n, distinct)):
        write_bag("reacher", [PlannedEpisode(10_000 + i, "expert" if i % 2 else "noisy", "expert" if i % 2 else
                                             "unlabelled")], folder, f"b{i:04d}", REPO / "learners")
        made.append(folder / f"b{i:04d}_mcap")
    for i in range(len(made), n):
        target = folder / f"b{i:04d}_mcap"
        shutil.copytree(made[i % distinct], target)
        made.append(target)
    return made


def lpt_makespan(durations: list[float], workers: int) -> float:
    """Longest task first, each to the worker free soonest (a list scheduler's makespan)."""
    loads = [0.0] * workers
    heapq.heapify(loads)
    for d in sorted(durations, reverse=True):
        heapq.heappush(loads, heapq.heappop(loads) + d)
    return max(loads)


def projection(paper: dict, node_counts=(8, 32, 128), seeds: int = 5, dwbc_steps: int = 500_000,
               cores_per_node=(1, 8)) -> dict:
    """The full table's makespan from the measured per-part training times (see assumptions)."""
    sys.path.insert(0, str(HERE))
    import paper_bench

    per_seed: dict[str, list[float]] = {}  # algorithm -> measured seconds per seed (at paper budgets)
    for row in paper["corpora"].values():
        for algo, part in row["algorithms"].items():
            seconds = part["train_s"] / len(part["seeds"])
            if algo == "dwbc":
                seconds *= dwbc_steps / part["config"]["steps"]
            per_seed.setdefault(algo, []).append(seconds)
    seconds = {a: statistics.median(v) for a, v in per_seed.items()}
    eval_s = 20.0  # 10 episodes of 1000 steps per seed, in-process MuJoCo (sim_bench: ~2 ms a step, generous)
    parts = [(t, c, a) for t in paper_bench.TASKS for c in paper_bench.PLAN for a in paper_bench.PLAN[c]]
    batched = [seeds * (seconds[a] + eval_s) for _, _, a in parts]  # a part: all seeds, as paper_bench runs them
    by_seed = [seconds[a] + eval_s for _, _, a in parts for _ in range(seeds)]  # one task per (part, seed)
    out = {"parts": len(parts), "tasks_one_seed_each": len(by_seed),
           "seconds_per_seed": {a: round(v, 1) for a, v in sorted(seconds.items())},
           "measured_parts": {a: len(v) for a, v in sorted(per_seed.items())},
           "total_cpu_hours": round(sum(batched) / 3600, 1), "nodes": {}}
    for n in node_counts:
        out["nodes"][str(n)] = {f"{k}_cores": {"batched_parts_h": round(lpt_makespan(batched, n * k) / 3600, 2),
                                               "one_seed_per_task_h": round(lpt_makespan(by_seed, n * k) / 3600, 2)}
                                for k in cores_per_node}
    out["longest_task_h"] = {"batched_part": round(max(batched) / 3600, 2), "one_seed": round(max(by_seed) / 3600, 2)}
    out["assumptions"] = [
        "a node of k cores runs k tasks at a time, one per core (one torch thread each, as the local pool's "
        "workers); figures for 1-core and 8-core nodes",
        "per-seed training time per algorithm: the median over the parts in benchmarks/results/paper.json "
        "(measured on this 2-core machine, two parts at a time), each part's time over its seeds (batched "
        "seeds cost no less than separate ones: conservative)",
        f"DWBC scaled linearly from its measured steps to {dwbc_steps}; the other algorithms at paper_bench's budgets",
        f"evaluation {eval_s:.0f} s per seed (10 episodes of up to 1000 steps)",
        "tasks scheduled longest first (LPT); no start-up, data transfer or stragglers counted; datasets "
        "on a shared file system (or copied to each node once)",
        "batched_parts_h: a part's seeds as one batched task (paper_bench's default); one_seed_per_task_h: "
        "paper_bench --seeds-per-task 1",
        "ant has no measured parts: its times are taken as the other tasks' (per algorithm)",
    ]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small budgets and 40 bags (a smoke run)")
    ap.add_argument("--bags", type=int, default=1000, help="small bags for the ingest figure")
    ap.add_argument("--out", type=Path, default=RESULTS / "cluster.json")
    ap.add_argument("--projection-only", action="store_true",
                    help="recompute only the projection (from paper.json) into the existing --out")
    args = ap.parse_args()
    if args.projection_only:
        result = json.loads(args.out.read_text())
        result["projection"] = projection(json.loads((RESULTS / "paper.json").read_text()))
        emit(result, args.out)
        return 0
    n_bags = 40 if args.quick else args.bags
    work = Path(tempfile.mkdtemp(prefix="oil_cluster_bench_"))
    scratch = Path(tempfile.mkdtemp(prefix="oilray-"))  # short: Ray's socket paths live under it
    result: dict = {"benchmark": "cluster", "quick": args.quick}
    try:
        jobs = workload(work, args.quick)
        result["workload"] = {"jobs": len(jobs), "steps": jobs[0]["config"]["steps"], "seeds_per_job": 2}
        # Each backend measured as a user meets it (workers started and their imports done inside the
        # time; a cluster's own start-up apart), the overhead pair twice, alternating, best of two:
        # the machine is shared.
        def pool_run(workers: int):
            with LocalBackend(workers, inline=False) as pool:
                return timed_map(pool, jobs)

        def ray_run(name: str, nodes: int, cpus: int):
            return on_cluster(scratch / name, nodes, cpus, lambda b: timed_map(b, jobs))

        pool_a, pool_scores = pool_run(2)
        ray_startup, (ray_a, ray_scores) = ray_run("a", 1, 2)
        pool_b, _ = pool_run(2)
        _, (ray_b, _) = ray_run("b", 1, 2)
        pool1_s, pool1_scores = pool_run(1)
        ray1_startup, (ray1_s, _) = ray_run("c", 1, 1)
        ray2_startup, (ray2_s, ray2_scores) = ray_run("d", 2, 1)
        pool_s, ray_s = min(pool_a, pool_b), min(ray_a, ray_b)
        result["overhead"] = {"local_pool_2_s": [round(pool_a, 2), round(pool_b, 2)],
                              "ray_1_node_2_cpus_s": [round(ray_a, 2), round(ray_b, 2)],
                              "ray_over_pool": round(ray_s / pool_s, 3), "target": "<= 1.10",
                              "ray_startup_s": round(ray_startup, 1),
                              "same_scores": ray_scores == pool_scores == pool1_scores == ray2_scores}
        result["scaling"] = {"local_pool": {"1": round(pool1_s, 2), "2": round(pool_s, 2),
                                            "speedup": round(pool1_s / pool_s, 2)},
                             "ray": {"1": round(ray1_s, 2), "2_nodes": round(ray2_s, 2),
                                     "speedup": round(ray1_s / ray2_s, 2)},
                             "ray_startup_s": {"1_node": round(ray1_startup, 1), "2_nodes": round(ray2_startup, 1)}}
        # Ingest: one process against one task per bag on 2 CPUs.
        bags = small_bags(work / "bags", n_bags)
        t0 = time.perf_counter()
        ingest(bags, config_path("reacher"), work / "one.oilds")
        one_s = time.perf_counter() - t0

        def through_ray(backend):
            t = time.perf_counter()
            ingest(bags, config_path("reacher"), work / "ray.oilds", backend=backend)
            return time.perf_counter() - t

        ingest_startup, ray_ingest_s = on_cluster(scratch / "e", 1, 2, through_ray)
        one, many = Dataset.load(work / "one.oilds"), Dataset.load(work / "ray.oilds")
        result["ingest"] = {"bags": n_bags, "transitions": len(one), "one_process_s": round(one_s, 2),
                            "ray_2_cpus_s": round(ray_ingest_s, 2), "speedup": round(one_s / ray_ingest_s, 2),
                            "target": ">= 1.7", "ray_startup_s": round(ingest_startup, 1),
                            "same_dataset": one.sha256 == many.sha256}
        paper = RESULTS / "paper.json"
        if paper.is_file():
            result["projection"] = projection(json.loads(paper.read_text()))
    finally:
        shutil.rmtree(work, ignore_errors=True)
        shutil.rmtree(scratch, ignore_errors=True)
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
