"""A real Ray cluster on this machine: a head and a worker node started with `ray start` as
separate processes (oil_nodes.compute.LocalCluster: loopback addresses, dashboard and usage
statistics off, its own ports, token and files under the test's tmp folder), used by real
drivers, and stopped, by process id, at the end.

* an ingest of several bags through it (one task per bag, one merge) writes the dataset a local
  ingest writes, byte for byte (the creation time apart);
* a small candidate set (rank_bench's, tiny budgets) trains on it and is scored offline and in
  closed loop on simulator actors, with the numbers a local run gives;
* paper_bench's parts, with a worker process killed in the middle: the part is run again (Ray's
  retry), the results equal an undisturbed local run's, and a rerun finds nothing left to do.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from oil_nodes.compute import LocalCluster, connect
from oil_nodes.ingest import ingest
from oil_nodes.procs import executable_path
from oil_nodes.sim.tasks import config_path

REPO = Path(__file__).resolve().parents[2]
BAGS = [REPO / "bags" / name for name in ("reacher_mixed_mcap", "reacher_history_mcap", "reacher_mixed_db3",
                                          "reacher_history_db3")]
ARRAYS = ("observations", "actions", "rewards", "terminals", "timeouts", "stale", "timestamps")


@pytest.fixture(scope="module")
def cluster():
    # Not under pytest's tmp_path: Ray's socket paths must stay short (LocalCluster says why).
    scratch = Path(tempfile.mkdtemp(prefix="oil-ray-"))
    try:
        ray_cluster = LocalCluster(scratch, nodes=2, cpus=1)
        try:
            yield ray_cluster
        finally:
            ray_cluster.stop()
            assert ray_cluster.processes() == []
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def same_dataset(a: Path, b: Path) -> None:
    for name in ARRAYS:
        assert (a / f"{name}.npy").read_bytes() == (b / f"{name}.npy").read_bytes(), name
    meta_a, meta_b = (json.loads((p / "meta.json").read_text()) for p in (a, b))
    meta_a.pop("created"), meta_b.pop("created")  # the clock at writing: the only field that may differ
    assert meta_a == meta_b


def test_ingest_through_the_cluster_is_a_local_ingest(cluster, tmp_path, ros_domain):
    env = {**cluster.env, "ROS_DOMAIN_ID": str(ros_domain)}
    proc = subprocess.run([str(executable_path("ingest")), *map(str, BAGS), "--task", "reacher", "-o",
                           str(tmp_path / "cluster.oilds"), "--cluster", cluster.address],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    ingest(BAGS, config_path("reacher"), tmp_path / "local.oilds")
    same_dataset(tmp_path / "cluster.oilds", tmp_path / "local.oilds")
    assert json.loads((tmp_path / "local.oilds" / "meta.json").read_text())["report"]["bags"] == len(BAGS)


TINY = {"bc_steps": 40, "dwbc_steps": 40, "coil": {"loops_per_trajectory": 2, "num_trajectories": 3,
                                                   "pretrain_steps": 10, "max_stages": 2},
        "coil_snapshot_every": 1, "bcnd": {"members": 2, "iterations": 1, "steps_per_iteration": 20}}


def test_candidates_train_and_rank_on_the_cluster_as_locally(cluster, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    import rank_bench
    from oil_nodes import ranking
    from oil_nodes.checkpoint import Checkpoint
    from oil_nodes.ranking import _train_run, candidate_runs, train_candidates
    from oil_nodes.sim import evaluate, make_task

    # The smallest set rank_bench --quick's steps make sense on: the judge's run and BC-all's (7 candidates).
    monkeypatch.setattr(ranking, "candidate_runs", lambda budget: candidate_runs(budget)[:2])

    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", cluster.env["RAY_AUTH_TOKEN_PATH"])
    dataset = tmp_path / "reacher_mixed.oilds"
    ingest([BAGS[0]], config_path("reacher"), dataset)
    with connect(cluster.address, ship=[REPO / "benchmarks"]) as backend:
        assert backend.describe() == {"backend": "ray", "workers": 2, "nodes": 2}
        candidates, judge = train_candidates(dataset, tmp_path / "cluster", TINY, report=lambda _: None,
                                             backend=backend)
        figures = rank_bench.score("reacher", dataset, candidates, judge, 2, 0, lambda _: None, backend)
    assert figures["candidates"] == len(candidates) == 7 and "dwbc_own_actions" in figures["criteria"]
    # The same run trained here, and the same candidates evaluated here, give the same numbers.
    bc_run = next(r for r in candidate_runs(TINY) if r.algorithm == "bc")
    local, _ = _train_run(bc_run, str(dataset), str(tmp_path / "local"))
    on_cluster = {c.name: c.checkpoint for c in candidates}
    task = make_task("reacher")
    for label, path in local:
        theirs = Checkpoint.load(on_cluster[label])
        ours = Checkpoint.load(path)
        for key, tensor in ours.policy.state_dict().items():
            assert np.array_equal(tensor.numpy(), theirs.policy.state_dict()[key].numpy()), (label, key)
        here = evaluate(task, ours.act, range(rank_bench.EVAL_SEED0, rank_bench.EVAL_SEED0 + 2)).normalized_score
        assert figures["scores"][label]["closed_loop"] == here


def hopper_corpus(folder: Path) -> None:
    from oil_nodes.nodes.corpora import write_bag
    from oil_nodes.sim.corpora import PlannedEpisode

    expert = "snapshot:hopper_sac/snapshot_0003.safetensors"
    plan = ([PlannedEpisode(40_000 + i, expert, "expert" if i < 1 else "unlabelled") for i in range(2)]
            + [PlannedEpisode(60_000 + i, "random", "unlabelled") for i in range(5)])
    write_bag("hopper", plan, folder, "hopper_expert_random_4", REPO / "learners")
    ingest([folder / "hopper_expert_random_4_mcap"], config_path("hopper"), folder / "hopper_expert_random_4.oilds")


def test_a_killed_worker_loses_no_part(cluster, tmp_path):
    corpora = tmp_path / "corpora"
    hopper_corpus(corpora)

    def command(out: Path, where: str) -> list[str]:
        return [sys.executable, str(REPO / "benchmarks" / "paper_bench.py"), "--quick", "--tasks", "hopper",
                "--corpora", "expert_random_4", "--algos", "bc", "--corpora-dir", str(corpora),
                "--out", str(out), "--cluster", where]

    run = subprocess.Popen(command(tmp_path / "cluster.json", cluster.address), env=cluster.env,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # An undisturbed run of the same parts on the local pool, beside it.
    local = subprocess.Popen(command(tmp_path / "local.json", "local"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and run.poll() is None and time.monotonic() < deadline:
        for pid in cluster.processes():  # a worker running a part: Ray names it after its task
            try:
                if Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::run_part"):
                    time.sleep(0.5)  # into the part
                    os.kill(pid, signal.SIGKILL)
                    killed = pid
                    break
            except (OSError, ProcessLookupError):
                continue
        time.sleep(0.05)
    out, err = run.communicate(timeout=300)
    assert killed is not None, "no worker was seen running a part"
    assert run.returncode == 0, out + err
    assert json.loads(out.strip().splitlines()[-1])["parts_run"] == 1
    local_out, local_err = local.communicate(timeout=300)
    assert local.returncode == 0, local_out + local_err
    ours, theirs = (json.loads((tmp_path / f"{name}.json").read_text())["corpora"]["hopper/expert_random_4"]
                    for name in ("cluster", "local"))
    assert set(ours["algorithms"]) == {"bc"}
    for algo, part in theirs["algorithms"].items():
        assert [s["returns"] for s in ours["algorithms"][algo]["per_seed"]] == [s["returns"] for s in part["per_seed"]]
    # Finished parts are never redone: a rerun on the cluster has nothing left.
    again = subprocess.run(command(tmp_path / "cluster.json", cluster.address), env=cluster.env, capture_output=True,
                           text=True, timeout=120)
    assert again.returncode == 0, again.stdout + again.stderr
    assert json.loads(again.stdout.strip().splitlines()[-1])["parts_run"] == 0


def test_corpora_rollouts_on_the_cluster_make_the_local_corpus(cluster, tmp_path):
    """The corpora command with --cluster rolls episodes out on the cluster's simulator actors, a
    chunk at a time, and writes the corpus a local run writes: the same episodes, the same dataset.
    (The bags' own bytes differ between any two runs, local ones too: rclpy's serializer leaves
    CDR alignment padding uninitialised.)"""
    from oil_nodes.sim.paper_corpora import LEARNER

    scores = json.loads((REPO / "benchmarks/results/learners.json").read_text())[LEARNER["hopper"]]
    (tmp_path / "learners.json").write_text(json.dumps({LEARNER["hopper"]: scores}))

    def corpora(where: str, cluster_arg: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "oil_nodes.nodes.corpora", "--task", "hopper", "--corpus",
                                 "random", "--transitions", "300", "--other-episodes", "20", "--out",
                                 str(tmp_path / where), "--snapshots", str(REPO / "learners"), "--scores",
                                 str(tmp_path / "learners.json"), "--results", str(tmp_path / f"{where}.json"),
                                 "--jobs", "1", "--cluster", cluster_arg],
                                env=cluster.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    runs = [corpora("cluster", cluster.address), corpora("local", "local")]
    for run in runs:
        out, err = run.communicate(timeout=300)
        assert run.returncode == 0, out[-2000:] + err[-3000:]
    rows = [json.loads((tmp_path / f"{where}.json").read_text())["tasks"]["hopper"]["corpora"]["random"]
            for where in ("cluster", "local")]
    assert rows[0] == rows[1]  # the dataset's sha256 among them
    assert rows[0]["episodes"] >= 20
    manifests = [json.loads((tmp_path / where / "hopper_random.json").read_text()) for where in ("cluster", "local")]
    assert manifests[0]["episodes"] == manifests[1]["episodes"]
