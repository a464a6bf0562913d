"""The trainer executable: a job with progress over DDS, Ctrl-C to a resumable
checkpoint, and the train action with feedback and cancel."""

import signal
import subprocess

import pytest
import torch
from oil_msgs.action import Train
from oil_msgs.msg import TrainingProgress
from rclpy.action import ActionClient
from rosutil import ros_node, spin_until

from conftest import CONFIG, REPO
from oil_nodes import procs
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.ingest import ingest
from oil_nodes.nodes.clients import send_goal, wait_future
from oil_nodes.train import resumable_path, train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("ds") / "reacher_mixed.oilds"
    ingest([REPO / "bags" / "reacher_mixed_mcap"], CONFIG / "reacher.yaml", path)
    return path


def trainer_cmd(*params):
    cmd = [str(procs.executable_path("trainer")), "--ros-args"]
    for p in params:
        cmd += ["-p", p]
    return cmd


def test_job_publishes_progress_and_saves(tmp_path, ros_domain, dataset):
    out = tmp_path / "bc.safetensors"
    progress = []
    with ros_node("watch", ros_domain) as (node, executor):
        node.create_subscription(TrainingProgress, "/trainer/progress", progress.append, 100)
        job = subprocess.Popen(trainer_cmd(f"dataset:={dataset}", "algorithm:=bc", f"output:={out}",
                                           "config.steps:=400", "config.log_every:=50", "wait_for_subscribers:=true"),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        spin_until(executor, lambda: job.poll() is not None, 120)
        spin_until(executor, lambda: progress and progress[-1].step == 400, 30)  # acknowledged: in our queue
    log = job.stdout.read()
    assert job.returncode == 0, log
    assert f"wrote {out}" in log and Checkpoint.load(out).algorithm == "bc"
    steps = [m.step for m in progress]
    assert steps and steps == sorted(steps) and steps[-1] == 400 and progress[-1].total_steps == 400
    assert progress[-1].loss_names == ["bc"]


def test_job_with_seeds_writes_a_checkpoint_per_seed(tmp_path, dataset):
    job = subprocess.run(trainer_cmd(f"dataset:={dataset}", "algorithm:=dwbc", f"output:={tmp_path / 'dwbc.safetensors'}",
                                     "seeds:=[0, 1]", "config.steps:=60", "holdout_episodes:=[1, 5]"),
                         capture_output=True, text=True, timeout=120)
    assert job.returncode == 0, job.stdout + job.stderr
    paths = [tmp_path / f"dwbc.seed{k}.safetensors" for k in (0, 1)]
    assert [Checkpoint.load(p).meta["seed"] for p in paths] == [0, 1]
    assert [Checkpoint.load(p).holdout_episodes for p in paths] == [[1, 5], [1, 5]]
    assert "seeds 0, 1" in job.stdout + job.stderr


def test_sigint_writes_a_resumable_checkpoint_that_finishes_the_same(tmp_path, ros_domain, dataset):
    out = tmp_path / "bc.safetensors"
    config = {"steps": 1500, "log_every": 100}
    params = [f"dataset:={dataset}", "algorithm:=bc", f"output:={out}", "seed:=2"] + [
        f"config.{k}:={v}" for k, v in config.items()]
    progress = []
    with ros_node("watch", ros_domain) as (node, executor):
        node.create_subscription(TrainingProgress, "/trainer/progress", progress.append, 100)
        job = subprocess.Popen(trainer_cmd(*params), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert spin_until(executor, lambda: len(progress) >= 3, 60), job.stdout.read() if job.poll() else ""
        job.send_signal(signal.SIGINT)
        job.wait(60)
    log = job.stdout.read()
    assert job.returncode == 0, log
    resume = resumable_path(out)
    assert "resumable checkpoint" in log and resume.is_file() and not out.exists()
    assert 300 <= Checkpoint.load(resume).metrics["steps"] < 1500
    done = train(dataset, "bc", out, config, seed=2, resume=resume)
    whole = train(dataset, "bc", tmp_path / "whole.safetensors", config, seed=2)
    assert done["finished"] and whole["finished"] and not resume.exists()
    a, b = Checkpoint.load(out).policy.state_dict(), Checkpoint.load(whole["checkpoint"]).policy.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_train_action_feedback_result_and_cancel(tmp_path, ros_domain, dataset):
    server = procs.start("trainer", {"serve": True}, tmp_path / "trainer.log")
    try:
        with ros_node("client", ros_domain) as (node, executor):
            client = ActionClient(node, Train, "/trainer/train")
            feedback = []
            goal = Train.Goal(dataset_path=str(dataset), algorithm="bc", output_path=str(tmp_path / "a.safetensors"),
                              config_yaml="{steps: 300, log_every: 50}")
            handle = send_goal(executor, client, goal, lambda m: feedback.append(m.feedback), timeout_s=60)
            result = wait_future(executor, handle.get_result_async(), 120, "result").result
            assert result.success and result.checkpoint_path == str(tmp_path / "a.safetensors"), result.message
            assert "steps" in result.metric_names and feedback and feedback[-1].progress.step == 300
            assert list(result.checkpoint_paths) == [result.checkpoint_path]
            # Several seeds in one goal: one batched run, one checkpoint per seed.
            goal = Train.Goal(dataset_path=str(dataset), algorithm="bc", output_path=str(tmp_path / "s{seed}.safetensors"),
                              config_yaml="{steps: 100}", seeds=[3, 8], holdout_episodes=[2])
            handle = send_goal(executor, client, goal, timeout_s=60)
            result = wait_future(executor, handle.get_result_async(), 120, "result").result
            assert result.success and list(result.checkpoint_paths) == [str(tmp_path / f"s{k}.safetensors") for k in (3, 8)]
            assert [Checkpoint.load(p).meta["seed"] for p in result.checkpoint_paths] == [3, 8]
            assert all(Checkpoint.load(p).holdout_episodes == [2] for p in result.checkpoint_paths)
            # A long goal, cancelled: the job stops and leaves a resumable checkpoint.
            feedback.clear()
            goal = Train.Goal(dataset_path=str(dataset), algorithm="bc", output_path=str(tmp_path / "b.safetensors"),
                              config_yaml="{steps: 1000000, log_every: 50}")
            handle = send_goal(executor, client, goal, lambda m: feedback.append(m.feedback))
            assert spin_until(executor, lambda: len(feedback) >= 2, 60)
            wait_future(executor, handle.cancel_goal_async(), 30, "cancel")
            result = wait_future(executor, handle.get_result_async(), 60, "result").result
            assert not result.success and "resumable" in result.message
            assert Checkpoint.load(result.checkpoint_path).resumable
            # A bad goal is refused with the reason.
            handle = send_goal(executor, client, Train.Goal(dataset_path=str(tmp_path / "none.oilds"), algorithm="bc"))
            result = wait_future(executor, handle.get_result_async(), 60, "result").result
            assert not result.success and "no meta.json" in result.message
    finally:
        procs.stop(server)
