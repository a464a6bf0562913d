"""Every node killed mid-work with SIGKILL (no chance to clean up), then run
again: nothing reported done is lost, nothing half-written is left where a
reader would take it as whole, and the rerun succeeds.

Real executables, real DDS, real training and MuJoCo; the kill is a real
SIGKILL of the real process."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import CONFIG, REPO
from oil_nodes import procs
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest
from oil_nodes.train import resumable_path, train

BAG = REPO / "bags" / "reacher_mixed_mcap"
SPEC = CONFIG / "reacher.yaml"
HELPERS = Path(__file__).resolve().parent / "helpers"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("ds") / "reacher_mixed.oilds"
    ingest([BAG], SPEC, path)
    return path


def wait_for(predicate, timeout_s: float, proc: subprocess.Popen | None = None, what: str = ""):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: the process ended ({proc.returncode}) first")
        time.sleep(0.02)
    raise AssertionError(f"{what}: not within {timeout_s} s")


def kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(10) == -signal.SIGKILL


# -- the trainer --------------------------------------------------------------

def test_trainer_killed_resumes_from_its_periodic_checkpoint_bit_for_bit(tmp_path, ros_domain, dataset):
    out = tmp_path / "bc.safetensors"
    config = {"steps": 1200, "log_every": 100, "hidden": [64, 64]}
    params = {"dataset": dataset, "algorithm": "bc", "output": out, "seed": 4, "checkpoint_every": 200,
              **{f"config.{k}": v for k, v in config.items()}}
    job = procs.start("trainer", params, tmp_path / "trainer.log")
    resume = resumable_path(out)
    try:  # killed once it has written its second periodic checkpoint
        wait_for(lambda: resume.is_file() and Checkpoint.load(resume).metrics["steps"] >= 400, 120, job,
                 "a periodic checkpoint at step 400")
        kill(job)
    finally:
        procs.stop(job)
    assert not out.exists(), "a killed job wrote its final checkpoint"
    saved = Checkpoint.load(resume)
    assert saved.resumable and saved.metrics["steps"] % 200 == 0 and saved.metrics["steps"] < 1200
    rerun = procs.start("trainer", {**params, "resume_from": "auto"}, tmp_path / "rerun.log")
    assert rerun.wait(180) == 0, (tmp_path / "rerun.log").read_text()
    assert out.is_file() and not resume.exists()
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]
    whole = train(dataset, "bc", tmp_path / "whole.safetensors", config, seed=4)
    a = Checkpoint.load(out).policy.state_dict()
    b = Checkpoint.load(whole["checkpoint"]).policy.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert Checkpoint.load(out).metrics["steps"] == 1200


# -- ingest -------------------------------------------------------------------

def killed_ingest(tmp_path: Path, out: Path, when: str) -> subprocess.CompletedProcess:
    """Ingest in a process that SIGKILLs itself at ``when`` of its dataset write (see the helper)."""
    return subprocess.run([sys.executable, HELPERS / "kill_during_write.py", when, BAG, SPEC, out],
                          capture_output=True, text=True, timeout=120)


def test_ingest_killed_mid_write_leaves_no_dataset_and_the_rerun_cleans_up(tmp_path, dataset):
    out = tmp_path / "data" / "r.oilds"
    run = killed_ingest(tmp_path, out, "after-observations")
    assert run.returncode == -signal.SIGKILL, run.stdout + run.stderr
    left = sorted(p.name for p in out.parent.iterdir())
    assert not out.exists() and len(left) == 1 and left[0].startswith(".r.oilds.partial-"), left
    assert (out.parent / left[0] / "observations.npy").is_file()  # it was killed halfway, not before
    again = subprocess.run([procs.executable_path("ingest"), BAG, "--spec", SPEC, "-o", out],
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert sorted(p.name for p in out.parent.iterdir()) == ["r.oilds"]  # the stale temporary is gone
    assert Dataset.load(out).id == Dataset.load(dataset).id


def test_ingest_killed_while_replacing_a_dataset_loses_neither(tmp_path, dataset):
    """Killed between moving the old dataset aside and renaming the new one in:
    the next write puts the old one back before anything else."""
    out = tmp_path / "r.oilds"
    ingest([BAG], SPEC, out)
    before = Dataset.load(out).id
    run = killed_ingest(tmp_path, out, "between-renames")
    assert run.returncode == -signal.SIGKILL, run.stdout + run.stderr
    assert not out.exists() and any(".r.oilds.old-" in p.name for p in tmp_path.iterdir())
    from oil_nodes.dataset import recover_interrupted_write
    recover_interrupted_write(out)
    assert Dataset.load(out).id == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".r.oilds")) == []


def test_a_live_writers_temporary_is_not_removed(tmp_path):
    """Only what dead processes left is cleaned: a concurrent writer's temporary stays."""
    from oil_nodes.atomic import remove_stale

    out = tmp_path / "r.oilds"
    sleeper = subprocess.Popen(["sleep", "30"])
    try:
        live = tmp_path / f".r.oilds.partial-{sleeper.pid}"
        live.mkdir()
        dead = subprocess.Popen(["true"])
        dead.wait()
        gone = tmp_path / f".r.oilds.partial-{dead.pid}"
        gone.mkdir()
        gone_too = tmp_path / f".r.partial-{dead.pid}.oilds"  # atomic.write_with's name for it
        gone_too.write_text("half")
        other = tmp_path / ".other.oilds.partial-999999"
        other.mkdir()
        assert sorted(remove_stale(out)) == sorted([gone, gone_too])
        assert live.is_dir() and other.is_dir() and not gone.exists() and not gone_too.exists()
    finally:
        sleeper.kill()
        sleeper.wait()


# -- sim_bridge, during rank's closed-loop evaluation --------------------------

@pytest.fixture(scope="module")
def candidates(tmp_path_factory, dataset):
    work = tmp_path_factory.mktemp("rank")
    judge = train(dataset, "dwbc", work / "judge.safetensors", {"steps": 200}, holdout=[1])["checkpoint"]
    paths = [train(dataset, "bc", work / f"bc{steps}.safetensors", {"steps": steps}, holdout=[1])["checkpoint"]
             for steps in (30, 100, 200, 400)]
    return judge, paths


@pytest.mark.slow
def test_rank_retries_or_reports_the_candidate_whose_sim_bridge_died(tmp_path, ros_domain, dataset, candidates):
    """sim_bridge SIGKILLed during the second candidate's evaluation and back a second later:
    the retry evaluates it. Killed again during the third's and back only once rank has
    given that one up: the third is reported failed, by name, and the fourth evaluated."""
    from simsys import logs, sim_system

    from oil_nodes.sim.evaluate import evaluate
    from oil_nodes.sim.tasks import make_task

    judge, paths = candidates
    episodes = 6  # a candidate's evaluation lasts ~0.5 s here: long enough to be killed inside it
    out = tmp_path / "ranking.json"
    rank_log = tmp_path / "rank.log"
    with sim_system(tmp_path, ros_domain, "reacher", level=None) as (node, executor, client, running):
        running["policy_server"] = procs.start("policy_server", {"checkpoint": judge, "use_sim_time": True},
                                               tmp_path / "policy_server.log")
        job = procs.start("rank", {"dataset": dataset, "judge": judge, "candidates": paths,
                                   "evaluate_episodes": episodes, "first_seed": 40, "output": out,
                                   "evaluation_stall_s": 4.0, "bridge_wait_s": 6.0}, rank_log)
        running["rank"] = job

        def log(path=rank_log):
            return path.read_text() if path.exists() else ""

        def restart(k):
            running["sim_bridge"] = procs.start("sim_bridge", {"task": "reacher", "mode": "lockstep"},
                                                tmp_path / f"sim_bridge_{k}.log")

        def kill_once_under_way(bridge_log, what):
            """SIGKILL once the bridge has ended the next candidate's first episode (its episodes
            are numbered on from the previous candidate's): a sleep instead let a whole
            evaluation finish first on a loaded machine."""
            wait_for(lambda: f"episode {episodes} (" in log(bridge_log), 90, job, what)
            kill(running["sim_bridge"])

        kill_once_under_way(tmp_path / "sim_bridge.log", "the second candidate's evaluation")
        assert "[1/4]" in log() and "[2/4]" not in log(), log()
        time.sleep(1.0)
        restart(1)  # evaluates the second again, from episode 0, then the third
        kill_once_under_way(tmp_path / "sim_bridge_1.log", "the third candidate's evaluation")
        assert "[2/4]" in log() and "[3/4]" not in log(), log()
        wait_for(lambda: "[3/4]" in log(), 90, job, "the third candidate given up")
        restart(2)
        assert job.wait(180) == 0, logs(tmp_path)
    record = json.loads(out.read_text())
    assert [c["checkpoint"] for c in record["candidates"]] == paths
    third = record["candidates"][2]
    assert np.isnan(third["closed_loop"])
    assert third["closed_loop_error"].startswith(f"candidate {Path(paths[2]).stem}: closed-loop evaluation failed")
    assert "closed loop FAILED" in log()
    retried = [line for line in log().splitlines() if "trying once more" in line]
    stems = [Path(p).stem for p in paths]
    # The second and third were retried, the first not. The fourth may be too: the bridge
    # restarted after the third was given up can take longer than bridge_wait_s to answer
    # on a loaded machine.
    assert [sum(f"candidate {stem}:" in line for line in retried) for stem in stems[:3]] == [0, 1, 1], retried
    task = make_task("reacher")
    for i in (0, 1, 3):  # evaluated (the second on its retry) as if nothing had happened
        c = record["candidates"][i]
        local = evaluate(task, Checkpoint.load(c["checkpoint"]).act, range(40, 40 + episodes)).normalized_score
        assert "closed_loop_error" not in c and abs(c["closed_loop"] - local) <= 5.0, (c, local)
    assert record["criteria"]  # compared over the three evaluated


# -- policy_server --------------------------------------------------------------

@pytest.mark.slow
def test_policy_server_killed_the_command_stream_stops_and_it_comes_back_inactive(tmp_path, ros_domain, dataset):
    """A robot streaming one observation at 50 Hz: every command it gets is the policy's answer
    to it; the SIGKILL stops the stream (no stray or safe command: nothing is sent); a restarted
    server (lifecycle-managed, autostart:=false, as on a robot) commands nothing until it is
    configured and activated, and then the same command again."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState
    from rosutil import ros_node, spin_until
    from test_policy_server import FakeRobot

    from oil_nodes.nodes.clients import call, wait_future

    policy = train(dataset, "bc", tmp_path / "bc.safetensors", {"steps": 200})["checkpoint"]
    params = {"checkpoint": policy, "autostart": False, "safe_command": "zero"}

    def managed(node, executor, log):
        server = procs.start("policy_server", params, log)
        change = node.create_client(ChangeState, "/policy_server/change_state")
        state = node.create_client(GetState, "/policy_server/get_state")
        label = lambda: call(executor, state, GetState.Request(), "get_state", timeout_s=120.0).current_state.label  # noqa: E731

        def transition(tid):
            req = ChangeState.Request()
            req.transition.id = tid
            assert wait_future(executor, change.call_async(req), 30.0, "change_state").success, tid
        return server, label, transition

    with ros_node("robot", ros_domain) as (node, executor):
        robot = FakeRobot(node)
        stream = lambda seconds: spin_until(executor, lambda: False, seconds, step=robot.publish)  # noqa: E731
        server, label, transition = managed(node, executor, tmp_path / "policy_server.log")
        try:
            assert label() == "unconfigured"
            transition(Transition.TRANSITION_CONFIGURE)
            transition(Transition.TRANSITION_ACTIVATE)
            assert label() == "active"
            assert spin_until(executor, lambda: len(robot.commands) >= 20, 60, step=robot.publish)
            answer = robot.commands[-1]
            assert answer != [0.0, 0.0] and all(c == answer for c in robot.commands), "one observation, one answer"
            kill(server)
            stream(0.3)  # what was in flight
            after_kill = len(robot.commands)
            stream(2.0)
            assert len(robot.commands) == after_kill, "commands after the kill"
            assert all(c == answer for c in robot.commands), "a wrong command came with the kill"
        finally:
            procs.stop(server)
        server, label, transition = managed(node, executor, tmp_path / "policy_server_again.log")
        try:
            assert label() == "unconfigured"
            stream(1.0)
            assert len(robot.commands) == after_kill, "a restarted server commanded before it was activated"
            transition(Transition.TRANSITION_CONFIGURE)
            assert label() == "inactive"
            stream(1.0)
            assert len(robot.commands) == after_kill, "an inactive server commanded"
            transition(Transition.TRANSITION_ACTIVATE)
            assert spin_until(executor, lambda: len(robot.commands) >= after_kill + 10, 60, step=robot.publish)
            assert all(c == answer for c in robot.commands)
        finally:
            procs.stop(server)


# -- the corpora command and paper_bench -------------------------------------------

def killpg_when(proc: subprocess.Popen, predicate, timeout_s: float, what: str) -> None:
    """SIGKILL the process and its workers (its whole process group, as an OOM kill or a power
    loss takes them) as soon as ``predicate`` holds."""
    try:
        wait_for(predicate, timeout_s, proc, what)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)


def test_corpora_killed_between_two_corpora_resumes_with_the_second_only(tmp_path):
    scores = tmp_path / "learners.json"
    learners = json.loads((REPO / "benchmarks/results/learners.json").read_text())
    scores.write_text(json.dumps({"hopper_sac": learners["hopper_sac"]}))
    out, results = tmp_path / "corpora", tmp_path / "corpora.json"
    command = [sys.executable, "-m", "oil_nodes.nodes.corpora", "--task", "hopper", "--corpus", "random", "--corpus",
               "medium", "--transitions", "100", "--other-episodes", "10", "--out", out, "--snapshots", REPO / "learners",
               "--scores", scores, "--results", results, "--jobs", "1"]
    first = subprocess.Popen([str(c) for c in command], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
    done = out / "hopper_random.oilds"
    killpg_when(first, done.exists, 180, "the first corpus ingested")
    assert not (out / "hopper_medium.oilds").exists(), "killed too late to leave the second corpus cut"
    assert (out / "hopper_medium.json").is_file() and (out / "hopper_medium_mcap").is_dir()  # written, not ingested
    kept = done.stat().st_ino, (done / "meta.json").stat().st_mtime_ns
    again = subprocess.run([str(c) for c in command], capture_output=True, text=True, timeout=180)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "hopper_random: written and ingested before: skipped" in again.stdout
    assert "hopper_medium: written before; ingesting it" in again.stdout
    assert "pool done" not in again.stdout  # nothing rolled out again
    assert (done.stat().st_ino, (done / "meta.json").stat().st_mtime_ns) == kept
    rows = json.loads(results.read_text())["tasks"]["hopper"]["corpora"]
    assert rows["random"]["dataset_sha256"] == Dataset.load(done).sha256
    assert rows["medium"]["dataset_sha256"] == Dataset.load(out / "hopper_medium.oilds").sha256
    assert rows["medium"]["episodes"] == 10
    assert sorted(p.name for p in out.iterdir()) == ["hopper_medium.json", "hopper_medium.oilds", "hopper_medium_mcap",
                                                     "hopper_random.json", "hopper_random.oilds", "hopper_random_mcap"]


@pytest.mark.slow
def test_paper_bench_killed_mid_run_redoes_only_the_parts_not_recorded(tmp_path):
    from oil_nodes.nodes.corpora import write_bag
    from oil_nodes.sim.corpora import PlannedEpisode
    from oil_nodes.sim.tasks import config_path

    expert, early = "snapshot:hopper_sac/snapshot_0003.safetensors", "snapshot:hopper_sac/snapshot_0001.safetensors"
    corpora = tmp_path / "corpora"
    plan = [PlannedEpisode(30_000 + i, early if i < 6 else expert, "unlabelled") for i in range(8)]
    write_bag("hopper", plan, corpora, "hopper_final", REPO / "learners")
    ingest([corpora / "hopper_final_mcap"], config_path("hopper"), corpora / "hopper_final.oilds")
    out = tmp_path / "paper.json"
    command = [str(c) for c in (sys.executable, REPO / "benchmarks" / "paper_bench.py", "--quick", "--tasks", "hopper",
                                "--corpora", "final", "--algos", "bc", "bc_topk", "--corpora-dir", corpora, "--out", out)]
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)

    def recorded():
        try:  # written whole or not at all: a reader never sees half a file
            return len(json.loads(out.read_text())["corpora"]["hopper/final"]["algorithms"]) if out.exists() else 0
        except ValueError as exc:
            raise AssertionError(f"{out} half-written: {exc}") from None

    killpg_when(first, lambda: recorded() >= 1, 300, "a first part recorded")
    before = json.loads(out.read_text())["corpora"]["hopper/final"]["algorithms"]
    assert len(before) == 1, "killed too late to cut the run"
    assert not [p.name for p in tmp_path.iterdir() if ".partial-" in p.name]  # the kill left no temporary
    again = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    summary = json.loads(again.stdout.strip().splitlines()[-1])
    assert (summary["parts_skipped"], summary["parts_run"]) == (1, 1)
    after = json.loads(out.read_text())["corpora"]["hopper/final"]["algorithms"]
    assert set(after) == {"bc", "bc_topk"}
    assert all(after[algo] == before[algo] for algo in before)  # what was done stays as it was
    assert "hopper/final" in (tmp_path / "paper.md").read_text()


def test_corpora_refuses_to_resume_a_corpus_made_with_other_options(tmp_path):
    from oil_nodes.nodes.corpora import resume_state

    (tmp_path / "hopper_random_mcap").mkdir()
    (tmp_path / "hopper_random.json").write_text(json.dumps({"made_with": {"transitions": 100, "other_episodes": 10}}))
    with pytest.raises(FileExistsError, match="hopper_random.json was made with"):
        resume_state("hopper", ["random"], tmp_path, {"transitions": 200_000, "other_episodes": 1000}, force=False)
    # A bag without its manifest (killed before the bag was closed): removed, to be written again.
    (tmp_path / "hopper_medium_mcap").mkdir()
    states = resume_state("hopper", ["random", "medium"], tmp_path, {"transitions": 100, "other_episodes": 10}, False)
    assert states == {"random": "ingest", "medium": "write"} and not (tmp_path / "hopper_medium_mcap").exists()
    assert resume_state("hopper", ["random"], tmp_path, {}, force=True) == {"random": "write"}
