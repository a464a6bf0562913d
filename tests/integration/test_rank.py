"""The rank executable: offline scores by a DWBC discriminator, closed-loop scores through a
running policy_server and sim_bridge, as a job and as the rank action."""

import json
import math

import pytest
from oil_msgs.action import Rank
from rclpy.action import ActionClient
from rosutil import ros_node, spin_until
from simsys import logs, sim_system

from conftest import CONFIG, REPO
from oil_nodes import procs
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.ingest import ingest
from oil_nodes.nodes.clients import send_goal, wait_future
from oil_nodes.sim.evaluate import evaluate
from oil_nodes.sim.tasks import make_task
from oil_nodes.train import train

HELD_OUT = 1  # reacher_mixed's second expert episode
ALL_CRITERIA = {"dwbc_discriminator", "dwbc_logit", "dwbc_own_actions", "expert_nll", "action_mse"}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    work = tmp_path_factory.mktemp("rank")
    ds = work / "reacher_mixed.oilds"
    ingest([REPO / "bags" / "reacher_mixed_mcap"], CONFIG / "reacher.yaml", ds)
    runs = {"judge": ("dwbc", {"steps": 300}), "bc_short": ("bc", {"steps": 30}), "bc": ("bc", {"steps": 400}),
            "bc_expert": ("bc_expert", {"steps": 400})}
    # One of the two expert episodes held out of every run: the one ranking scores on.
    paths = {name: train(ds, algo, work / f"{name}.safetensors", config, holdout=[HELD_OUT])["checkpoint"]
             for name, (algo, config) in runs.items()}
    paths["saw_it"] = train(ds, "bc", work / "saw_it.safetensors", {"steps": 30})["checkpoint"]
    return ds, paths


def test_rank_job_scores_offline_and_in_closed_loop(tmp_path, ros_domain, trained):
    ds, paths = trained
    candidates = [paths[n] for n in ("bc_short", "bc", "bc_expert")]
    out = tmp_path / "ranking.json"
    with sim_system(tmp_path, ros_domain, "reacher", level=None) as (node, executor, client, running):
        running["policy_server"] = procs.start("policy_server", {"checkpoint": paths["judge"], "use_sim_time": True},
                                               tmp_path / "policy_server.log")
        job = procs.start("rank", {"dataset": str(ds), "judge": paths["judge"], "candidates": candidates,
                                   "evaluate_episodes": 3, "first_seed": 40, "output": str(out)}, tmp_path / "rank.log")
        assert job.wait(300) == 0, logs(tmp_path)
    record = json.loads(out.read_text())
    assert [c["checkpoint"] for c in record["candidates"]] == candidates
    task = make_task("reacher")
    for c in record["candidates"]:
        local = evaluate(task, Checkpoint.load(c["checkpoint"]).act, range(40, 43)).normalized_score
        assert abs(c["closed_loop"] - local) <= 5.0, (c, local)
        assert 0 < c["dwbc_discriminator"] < 1 and c["action_mse"] <= 0
    assert set(record["criteria"]) == ALL_CRITERIA and record["holdout_episodes"] == [HELD_OUT]
    chosen = record["pick"]  # the answer: one candidate, by d on its own actions, and how sure
    best = max(record["candidates"], key=lambda c: c["dwbc_own_actions"])
    assert chosen["criterion"] == "dwbc_own_actions" and chosen["checkpoint"] == best["checkpoint"]
    assert 0 < chosen["confidence"] <= 1 and chosen["draws"] == 1000
    text = (tmp_path / "rank.log").read_text()
    assert "| candidate |" in text and "| dwbc_discriminator |" in text and f"pick: {best['name']}" in text
    # A candidate that was trained on the held-out expert episode is refused by name.
    job = procs.start("rank", {"dataset": str(ds), "judge": paths["judge"], "candidates": [paths["saw_it"]],
                               "output": str(tmp_path / "refused.json")}, tmp_path / "refused.log")
    assert job.wait(120) == 1
    assert f"candidate {paths['saw_it']} was trained on episodes [{HELD_OUT}]" in (tmp_path / "refused.log").read_text()


def test_rank_action_offline_and_a_judge_without_discriminator(tmp_path, ros_domain, trained):
    ds, paths = trained
    server = procs.start("rank", {"serve": True}, tmp_path / "rank.log")
    try:
        with ros_node("client", ros_domain) as (node, executor):
            action = ActionClient(node, Rank, "/rank/rank")

            def run(judge, **fields):
                feedback = []
                goal = Rank.Goal(dataset=str(ds), judge_checkpoint=judge,
                                 candidate_checkpoints=[paths["bc"], paths["bc_expert"]], **fields)
                handle = send_goal(executor, action, goal, feedback.append)
                return wait_future(executor, handle.get_result_async(), 120, "result").result, feedback

            result, feedback = run(paths["judge"], holdout_episodes=[HELD_OUT], fqe_steps=20)
            assert result.success, result.message
            # Feedback and result are separate topics: the last feedback may arrive after the result.
            spin_until(executor, lambda: len(feedback) >= 2, 10.0)
            assert [f.feedback.candidates_done for f in feedback] == [1, 2]
            assert len(result.scores) == 14
            assert {s.criterion for s in result.scores} == ALL_CRITERIA | {"fqe", "rank_average"}
            assert all(s.offline_rank in (1, 2) and math.isnan(s.closed_loop_score) for s in result.scores)
            assert not result.criteria  # nothing evaluated, nothing to correlate
            # With FQE, the pick is the top candidate by the rank average of d on own actions and FQE.
            top = next(s for s in result.scores if s.criterion == "rank_average" and s.offline_rank == 1)
            assert (result.pick_checkpoint, result.pick_criterion) == (top.checkpoint, "rank_average")
            assert 0 < result.pick_confidence <= 1 and "confidence" in result.message
            bad, _ = run(paths["bc"])
            assert not bad.success and "no discriminator" in bad.message
    finally:
        procs.stop(server)
