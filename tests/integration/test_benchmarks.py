"""The benchmarks run (quick mode) and print the figures they promise."""

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO


def run_bench(script, tmp_path, *args):
    out = tmp_path / "result.json"
    proc = subprocess.run([sys.executable, REPO / "benchmarks" / script, "--quick", "--out", out, *args],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    line = json.loads(proc.stdout.strip().splitlines()[-1])
    assert json.loads(out.read_text()) == line
    return line


def test_sim_bench_quick(tmp_path):
    line = run_bench("sim_bench.py", tmp_path)
    assert set(line["tasks"]) == {"reacher", "inverted_double_pendulum"}
    for figures in line["tasks"].values():
        assert figures["steps"] > 0
        assert figures["ros_lockstep_steps_per_s"] > 0 and figures["in_process_steps_per_s"] > 0
        assert figures["ros_over_in_process"] == round(
            figures["ros_lockstep_steps_per_s"] / figures["in_process_steps_per_s"], 4) or abs(
            figures["ros_over_in_process"] - figures["ros_lockstep_steps_per_s"] / figures["in_process_steps_per_s"]) < 1e-3
    rendering = line["rendering"]
    assert rendering["task"] == "reacher_camera" and rendering["mujoco_gl"]
    for size in ("84x84", "128x128"):
        assert rendering[size]["sim_bridge_frames_per_s"] > 0 and rendering[size]["steps_with_frame_per_s"] > 0


def test_ingest_bench_quick(tmp_path):
    line = run_bench("ingest_bench.py", tmp_path)
    for storage in ("mcap", "sqlite3"):
        figures = line["storage"][storage]
        assert figures["messages"] > 8000 and figures["transitions"] == 2000
        assert figures["rosbags_read_deserialize_msgs_per_s"] > 0 and figures["ingest_msgs_per_s"] > 0
        assert figures["dataset_bytes"] > 0 and figures["ingest_peak_python_bytes"] > 0
    cam = line["camera_jpeg"]
    assert cam["frames"] == cam["transitions"] == 300 and cam["dataset_bytes"] > 300 * 84 * 84 * 3
    assert cam["ingest_frames_per_s"] > 0 and cam["rosbags_cv2_frames_per_s"] > 0 and cam["ratio_vs_rosbags_cv2"] > 0
    assert cam["peak_resident_growth_bytes"] >= 0 and cam["decode_ms_per_frame"] > 0


def test_algo_bench_quick(tmp_path):
    line = run_bench("algo_bench.py", tmp_path)
    rows = line["corpora"]
    assert set(rows) == {"reacher_mixed", "reacher_history"}
    assert set(rows["reacher_mixed"]["algorithms"]) == {"bc", "bc_expert", "bc_topk", "coil", "dwbc", "bcnd"}
    assert set(rows["reacher_history"]["algorithms"]) == {"bc", "bc_topk", "coil", "bcnd"}  # no expert labels there
    for row in rows.values():
        assert -50 < row["behaviour"]["mean"] <= row["behaviour"]["best_1pct"] <= 110
        for a in row["algorithms"].values():
            assert len(a["scores"]) == 1 and a["train_s"] > 0
    assert set(line["figure1"]["reacher_history"]) == {"10", "25", "50", "100"}
    assert line["dwbc_over_bc_time_per_step"] > 0
    assert (tmp_path / "result.md").is_file() and (tmp_path / "result.png").stat().st_size > 1000


def test_policy_latency_quick(tmp_path):
    line = run_bench("policy_latency.py", tmp_path)
    assert set(line["tasks"]) == {"reacher", "inverted_double_pendulum"} and line["rate_hz"] == 500
    for figures in line["tasks"].values():
        assert figures["inference_ms"] > 0
        for who in ("echo", "policy_server"):
            run = figures[who]
            # How many cycles get their command, and how fast, are the benchmark's figures (a
            # machine loaded far beyond two busy loops answered 6% of them); here it only has to answer.
            assert run["cycles"] == 1000 and run["commands"] > 0, (who, run)
            assert 0 < run["p50_ms"] <= run["p99_ms"]
        assert "500" in figures["sweep"] and figures["p50_over_floor_ms"] is not None
    camera = line["camera"]
    assert camera["rate_hz"] == 30 and camera["inference_ms"] > 0 and camera["decode_ms"] > 0
    for who in ("echo", "policy_server"):
        assert camera[who]["cycles"] == 90 and camera[who]["commands"] > 0, (who, camera[who])


def test_rank_bench_quick(tmp_path):
    line = run_bench("rank_bench.py", tmp_path)
    reacher = line["tasks"]["reacher"]
    assert reacher["candidates"] >= 12 and len(reacher["scores"]) == reacher["candidates"]
    assert "DWBC seed 0 final" in reacher["scores"]  # the candidates' labels, not their files' names
    for criterion in ("dwbc_discriminator", "expert_nll", "action_mse"):
        c = reacher["criteria"][criterion]
        assert -1 <= c["spearman"] <= 1 and -1 <= c["kendall"] <= 1 and c["regret"] >= 0
        assert c["top_pick"] in reacher["scores"]
    assert "| candidate |" in (tmp_path / "result.md").read_text()
    chosen, closed = reacher["pick"], {n: s["closed_loop"] for n, s in reacher["scores"].items()}
    assert chosen["criterion"] == "rank_average" and chosen["name"] == reacher["criteria"]["rank_average"]["top_pick"]
    assert 0 < chosen["confidence"] <= 1 and chosen["regret"] == pytest.approx(max(closed.values()) - closed[chosen["name"]])
    # Recomputed from the recorded scores alone: the same figures, the run's confidence kept.
    again = run_bench("rank_bench.py", tmp_path, "--recompare")["tasks"]["reacher"]
    assert again["pick"] == chosen and again["criteria"] == reacher["criteria"]
    assert "rank's pick, by rank_average" in (tmp_path / "result.md").read_text()


def test_train_bench_quick(tmp_path):
    line = run_bench("train_bench.py", tmp_path)
    cpu = line["cpu"]
    assert line["seed_counts"] == [1, 2] and line["conditions"]["torch_threads"] >= 1
    assert cpu["matmul_gflops"] > 0 and cpu["plain_pytorch_bc_ms_per_step"] > 0
    for name in ("bc", "dwbc", "coil"):
        for k in ("1", "2"):
            figures = cpu["algorithms"][name][k]
            assert figures["ms_per_seed_step"] > 0 and figures["over_floor"] > 0
            assert figures["cpu_ms_per_seed_step"] > 0
    assert cpu["step_gflop"]["dwbc"] > cpu["step_gflop"]["bc"] > 0
    assert cpu["ratios"]["dwbc_over_bc_K1"] > 0 and cpu["ratios"]["floor_dwbc_over_bc"] > 1
    images = line["images"]["cpu"]
    assert set(images) == {"bc_84x84", "dwbc_84x84", "bc_128x128", "dwbc_128x128"}
    assert all(f["ms_per_step"] > 0 and f["cpu_ms_per_step"] > 0 for f in images.values())


def test_paper_bench_quick_resumes(tmp_path, monkeypatch):
    """On two tiny hopper corpora written like `make corpora`'s: every planned algorithm runs,
    is scored beside the behaviour and the paper's numbers, and a second run has nothing left;
    a variant's run goes beside the defaults."""
    from oil_nodes.ingest import ingest
    from oil_nodes.nodes.corpora import write_bag
    from oil_nodes.sim.corpora import PlannedEpisode
    from oil_nodes.sim.tasks import config_path

    expert, early = "snapshot:hopper_sac/snapshot_0003.safetensors", "snapshot:hopper_sac/snapshot_0001.safetensors"
    plans = {"final": [PlannedEpisode(30_000 + i, early if i < 6 else expert, "unlabelled") for i in range(8)],
             "expert_random_4": [PlannedEpisode(40_000 + i, expert, "expert" if i < 2 else "unlabelled") for i in range(3)]
             + [PlannedEpisode(60_000 + i, "random", "unlabelled") for i in range(20)]}
    corpora = tmp_path / "corpora"
    for corpus, plan in plans.items():
        write_bag("hopper", plan, corpora, f"hopper_{corpus}", REPO / "learners")
        ingest([corpora / f"hopper_{corpus}_mcap"], config_path("hopper"), corpora / f"hopper_{corpus}.oilds")
    out = tmp_path / "paper.json"
    command = [sys.executable, REPO / "benchmarks" / "paper_bench.py", "--quick", "--tasks", "hopper", "--corpora",
               "final", "expert_random_4", "--corpora-dir", corpora, "--out", out, "--progress-every", "0"]
    runs = []
    for _ in range(2):
        proc = subprocess.run(command, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        # a part's progress while it trains (the second run has nothing to train)
        assert ("    hopper/expert_random_4 dwbc seeds [0]: step " in proc.stderr) == (not runs), proc.stderr
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    assert (runs[0]["parts_run"], runs[1]["parts_run"], runs[1]["parts_skipped"]) == (8, 0, 8)
    checkpoints = Path(runs[0]["checkpoints"])  # kept for dwbc_weights.py and the like
    assert len(list(checkpoints.glob("hopper_*.safetensors"))) == 8 and "checkpoints" not in runs[1]
    shutil.rmtree(checkpoints)
    doc = json.loads(out.read_text())
    final, er = doc["corpora"]["hopper/final"], doc["corpora"]["hopper/expert_random_4"]
    assert set(final["algorithms"]) == {"bc", "bc_topk", "coil", "bcnd"}
    assert set(er["algorithms"]) == {"bc", "bc_expert", "dwbc", "bcnd"}
    assert er["behaviour"]["expert_episodes"] == 2 and final["behaviour"]["episodes"] == 8
    assert final["behaviour"]["return_mean"] <= final["behaviour"]["return_best_1pct"]
    for row in (final, er):
        for r in row["algorithms"].values():
            assert len(r["per_seed"]) == 1 and len(r["per_seed"][0]["returns"]) == 2 and r["train_s"] > 0
            assert r["dataset_sha256"] == row["dataset_sha256"]  # each part names the dataset it read
    assert doc["paper"]["hopper/final"]["coil"][0] == 2872.5
    assert doc["paper"]["hopper/medium"]["source"].startswith("COIL poster, Table 2")
    assert doc["paper"]["hopper/medium"]["best_1pct"] == 3076.4
    course = final["algorithms"]["coil"]["per_seed"][0]["curriculum"]
    assert course["stages"] >= 1 and course["stop_reason"] and 1 <= len(course["picked_return"]) <= min(course["stages"], 100)
    # DWBC's weight by who acted: the labelled set, then D_o's expert and random episodes, D_o's shares summing to 1.
    weights = er["algorithms"]["dwbc"]["per_seed"][0]["weights_by_source"]
    assert list(weights) == ["labelled expert (D_e)", f"unlabelled demonstrator:{expert}", "unlabelled demonstrator:random"]
    assert weights["labelled expert (D_e)"]["transitions"] == sum(
        e["length"] for e in json.loads((corpora / "hopper_expert_random_4.oilds" / "meta.json").read_text())["episodes"]
        if e["label"] == "expert")
    assert abs(sum(g["unlabelled_weight_share"] for g in list(weights.values())[1:]) - 1) < 1e-3
    table = (tmp_path / "paper.md").read_text()
    assert "| hopper/final |" in table and ", 1 seed)" in table  # fewer than 5 seeds: said in the cell
    # Every row the tables call for is there, run or not, and the ones not run say why.
    assert "| walker2d/final | not built | not built | not run |" in table
    assert "`benchmarks/learners.py ant_history`) has not been run (4 parts): ant/final bc, ant/final bc_topk" in table
    # The quick run's single seed is short of the 5 called for; the waiting parts' cost is said.
    assert "- run on fewer than the 5 seeds called for" in table and "hopper/final bc" in table
    assert "- waiting for CPU time (" in table and " core-hours): " in table
    (tmp_path / "paper.md").unlink()
    proc = subprocess.run(command[:2] + ["--table", "--out", out], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and (tmp_path / "paper.md").read_text() == table, proc.stderr
    # A variant (other options) is recorded apart and leaves the defaults' table as it was.
    before = er["algorithms"]["dwbc"]
    proc = subprocess.run(command[:6] + ["expert_random_4", "--corpora-dir", corpora, "--out", out, "--algos", "dwbc",
                                         "--variant", "floor_5", "--config", '{"labelled_weight_floor": 5.0}'],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    shutil.rmtree(json.loads(proc.stdout.strip().splitlines()[-1])["checkpoints"])
    er = json.loads(out.read_text())["corpora"]["hopper/expert_random_4"]
    assert er["algorithms"]["dwbc"] == before and list(er["variants"]) == ["floor_5"]
    floored = er["variants"]["floor_5"]["dwbc"]
    assert floored["config"]["labelled_weight_floor"] == 5.0
    assert floored["per_seed"][0]["weights_by_source"]["labelled expert (D_e)"]["weight_mean"] >= 5.0  # as trained
    assert "floor_5 / dwbc" in (tmp_path / "paper.md").read_text()
    # Asked for more seeds, a part trains only the missing ones and keeps those recorded.
    proc = subprocess.run(command + ["--algos", "bc_expert", "--seeds", "2"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "bc_expert: seeds [0] done before" in proc.stderr, proc.stdout + proc.stderr
    assert "bc_expert seeds [1]: step " in proc.stderr and "seeds [0]: step" not in proc.stderr, proc.stderr
    shutil.rmtree(json.loads(proc.stdout.strip().splitlines()[-1])["checkpoints"])
    topped = json.loads(out.read_text())["corpora"]["hopper/expert_random_4"]["algorithms"]["bc_expert"]
    kept = er["algorithms"]["bc_expert"]
    assert topped["seeds"] == [0, 1] and topped["per_seed"][0] == {"dataset_sha256": kept["dataset_sha256"],
                                                                     **kept["per_seed"][0]}
    assert topped["per_seed"][1]["dataset_sha256"] == er["dataset_sha256"]
    # A rebuild of the corpus (other sha256, the same episodes and returns) keeps seeds too; another corpus does not.
    monkeypatch.syspath_prepend(REPO / "benchmarks")  # paper_bench imports its neighbours as a script does
    spec = importlib.util.spec_from_file_location("paper_bench", REPO / "benchmarks" / "paper_bench.py")
    paper_bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(paper_bench)
    rebuilt = {"dataset_sha256": "0" * 64, "behaviour": er["behaviour"]}
    assert len(paper_bench.topped_up(kept, [0, 1, 2], kept["config"], er, rebuilt)) == 1
    other = {**rebuilt, "behaviour": {**er["behaviour"], "return_mean": er["behaviour"]["return_mean"] + 1}}
    assert paper_bench.topped_up(kept, [0, 1, 2], kept["config"], er, other) == []
    assert paper_bench.topped_up(kept, [0, 1, 2], {**kept["config"], "steps": 7}, er, rebuilt) == []
    # The row's behaviour is its latest part's: once another build's part lands, it says nothing of this one's.
    assert paper_bench.topped_up(kept, [0, 1, 2], kept["config"], {**er, "dataset_sha256": "1" * 64}, rebuilt) == []
    # A variant at another budget than its defaults' part is refused before anything trains.
    proc = subprocess.run([sys.executable, REPO / "benchmarks" / "paper_bench.py", "--tasks", "hopper", "--corpora",
                           "expert_random_4", "--corpora-dir", corpora, "--out", out, "--algos", "dwbc",
                           "--variant", "d_every_5", "--config", '{"d_update_every": 5}'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "the defaults' part ran on {'steps': 100}" in proc.stderr, proc.stderr
    # expert_random_1 holds expert_random_4's episodes, one labelled: the label-blind parts are copied, not trained.
    relabelled = [PlannedEpisode(e.seed, e.level, "expert" if i < 1 else "unlabelled")
                  for i, e in enumerate(plans["expert_random_4"])]
    write_bag("hopper", relabelled, corpora, "hopper_expert_random_1", REPO / "learners")
    ingest([corpora / "hopper_expert_random_1_mcap"], config_path("hopper"), corpora / "hopper_expert_random_1.oilds")
    proc = subprocess.run(command[:6] + ["expert_random_1", "--corpora-dir", corpora, "--out", out,
                                         "--algos", "bc", "bc_expert", "bcnd"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    line = json.loads(proc.stdout.strip().splitlines()[-1])
    shutil.rmtree(line["checkpoints"])
    assert (line["parts_run"], line["parts_copied"]) == (1, 2), proc.stderr
    doc = json.loads(out.read_text())
    er, er1 = doc["corpora"]["hopper/expert_random_4"], doc["corpora"]["hopper/expert_random_1"]
    assert er1["behaviour"]["expert_episodes"] == 1 and er1["dataset_sha256"] == er["dataset_sha256"]
    for algo in ("bc", "bcnd"):
        assert er1["algorithms"][algo] == {**er["algorithms"][algo], "same_data_as": "hopper/expert_random_4"}
    assert "same_data_as" not in er1["algorithms"]["bc_expert"]  # it reads the labels: trained on this corpus
    assert ", as expert_random_4) |" in (tmp_path / "paper.md").read_text()


def test_camera_pipeline_quick(tmp_path):
    """Pixels against the state on the bundled camera corpus: recorded bags, two ingests, BC-expert
    and DWBC on each, all served over ROS (one seed, 3 episodes each)."""
    results = tmp_path / "camera.json"
    proc = subprocess.run([sys.executable, REPO / "benchmarks" / "camera_pipeline.py", "--quick", "--bags", REPO / "bags",
                           "--out", tmp_path / "work", "--results", results], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    line = json.loads(proc.stdout.strip().splitlines()[-1])
    assert json.loads(results.read_text()) == line
    assert set(line["checkpoints"]) == {f"{a} {kind} seed 0" for a in ("BC-expert", "DWBC") for kind in ("pixels", "state")}
    for row in line["algorithms"].values():
        assert row["pixels_over_state"] == round(row["pixels"]["normalized_mean"] / row["state"]["normalized_mean"], 3)
