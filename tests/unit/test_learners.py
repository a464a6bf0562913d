"""benchmarks/learners.py: the online learners stop, resume and keep a history.

A real stable-baselines3 PPO on Hopper-v5 with a tiny budget (a few thousand
env steps), run twice through the command line as a user runs it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

REPO = Path(__file__).resolve().parent.parent.parent
SCRIPT = REPO / "benchmarks" / "learners.py"


def learner(tmp: Path, *args: str) -> dict:
    cmd = [sys.executable, str(SCRIPT), "hopper", "--snapshot-every", "512",
           "--state", str(tmp / "state"), "--snapshots", str(tmp / "snap"), *args]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def two_chunks(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("learner")
    first = learner(tmp, "--until-steps", "1024")
    state_after_first = json.loads((tmp / "state" / "hopper" / "state.json").read_text())
    second = learner(tmp, "--until-steps", "2048")
    return tmp, first, state_after_first, second


def test_a_stopped_learner_resumes_where_it_left_off(two_chunks):
    tmp, first, state1, second = two_chunks
    assert (first["resumed"], first["from_steps"], first["env_steps"]) == (False, 0, 1024)
    assert (second["resumed"], second["from_steps"], second["env_steps"]) == (True, 1024, 2048)
    assert state1["num_timesteps"] == 1024 and state1["next_index"] == 3
    log = json.loads((tmp / "snap" / "hopper" / "log.json").read_text())
    snaps = log["snapshots"]
    # Numbering and step counts continue across the stop; nothing is written twice.
    assert [s["index"] for s in snaps] == [0, 1, 2, 3, 4]
    assert [s["env_steps"] for s in snaps] == [0, 512, 1024, 1536, 2048]
    assert sorted(p.name for p in (tmp / "snap" / "hopper").iterdir()) == [
        "log.json", *[f"snapshot_{i:04d}.safetensors" for i in range(5)]]
    # Every finished training episode is logged once, with the raw return.
    for s in snaps[1:]:
        assert s["episodes_since_previous"] == len(s["returns_since_previous"]) > 0
        assert len(s["lengths_since_previous"]) == s["episodes_since_previous"]
    assert snaps[0]["episodes_since_previous"] == 0
    state2 = json.loads((tmp / "state" / "hopper" / "state.json").read_text())
    steps_logged = sum(sum(s["lengths_since_previous"]) for s in snaps) + sum(state2["pending_lengths"])
    assert steps_logged <= 2048
    assert state2["chunks"] == 2 and state2["num_timesteps"] == 2048


def test_a_snapshot_is_the_learners_actor_in_float16(two_chunks, tmp_path):
    """A snapshot's actor, evaluated by hand, is the sb3 policy's mean action
    (to float16 rounding) on VecNormalize-normalised observations."""
    import importlib.util

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    spec = importlib.util.spec_from_file_location("learners", SCRIPT)
    learners = importlib.util.module_from_spec(spec)
    sys.modules["learners"] = learners  # dataclasses look their module up
    spec.loader.exec_module(learners)
    tmp, *_ = two_chunks
    state = tmp / "state" / "hopper"
    model = PPO.load(str(state / "model.zip"), device="cpu")
    vecnorm = VecNormalize.load(str(state / "vecnormalize.pkl"), learners._make_env(learners.LEARNERS["hopper"], 0))
    learners.write_snapshot(tmp_path / "s.safetensors", model, vecnorm, learners.LEARNERS["hopper"], 9, 2048)
    snap = load_file(str(tmp_path / "s.safetensors"))
    assert snap["pi.0.weight"].dtype == np.float16 and snap["obs_mean"].dtype == np.float64
    assert not np.allclose(snap["obs_var"], 1.0)  # the normaliser's statistics, not defaults
    rng = np.random.default_rng(0)
    raw = rng.normal(size=(16, 11)) * 2.0
    obs = np.clip((raw - snap["obs_mean"]) / np.sqrt(snap["obs_var"] + 1e-8), -10, 10)
    np.testing.assert_allclose(obs, vecnorm.normalize_obs(raw), atol=1e-9)
    h = obs.astype(np.float32)
    for i in range(2):
        h = np.maximum(h @ snap[f"pi.{i}.weight"].astype(np.float32).T + snap[f"pi.{i}.bias"], 0)
    mean = h @ snap["mean.weight"].astype(np.float32).T + snap["mean.bias"]
    with torch.no_grad():
        want = model.policy.get_distribution(torch.as_tensor(obs, dtype=torch.float32)).distribution.mean.numpy()
    np.testing.assert_allclose(mean, want, atol=2e-2)
    np.testing.assert_allclose(snap["log_std"].astype(np.float32), model.policy.log_std.detach().numpy(), atol=1e-2)


def test_the_learning_history_is_regenerated_from_the_snapshots(two_chunks, tmp_path):
    """history_plan rolls snapshot k out once per episode the learner ran after it
    (before k + 1), seeded; the two return histories can be set side by side."""
    from oil_nodes.sim import make_task
    from oil_nodes.sim.paper_corpora import compare_histories, history_plan, real_history, run_plan

    tmp, *_ = two_chunks
    log = json.loads((tmp / "snap" / "hopper" / "log.json").read_text())
    plan = history_plan(log, "hopper")
    snaps = log["snapshots"]
    assert [p.level for p in plan] == [f"snapshot:hopper/{snaps[k]['file']}" for k in range(4)
                                       for _ in range(snaps[k + 1]["episodes_since_previous"])]
    assert len({p.seed for p in plan}) == len(plan)
    task = make_task("hopper")
    first = run_plan(task, tmp / "snap", plan[:12])
    again = run_plan(task, tmp / "snap", plan[:12])
    task.close()
    assert [e.return_ for e in first] == [e.return_ for e in again]  # deterministic
    assert len({round(e.return_, 6) for e in first}) > 1  # stochastic actions, a seed each
    real = real_history(log)
    assert len(real) == len(plan)
    cmp = compare_histories(real, [e.return_ for e in first])
    assert sum(cmp["real_counts"]) == len(real) and sum(cmp["regenerated_counts"]) == 12
    assert 0.0 <= cmp["ks_distance"] <= 1.0
    # The command writes it beside the learner's scores.
    results = tmp_path / "learners.json"
    done = subprocess.run([sys.executable, str(SCRIPT), "hopper", "--compare-history", "--snapshots", str(tmp / "snap"),
                           "--results", str(results)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    written = json.loads(results.read_text())["hopper"]["history_comparison"]
    assert written["episodes"] == [len(plan), len(plan)]
    assert written["transitions"][0] == sum(sum(s["lengths_since_previous"]) for s in snaps)
    assert compare_histories([1.0, 2.0], [1.0, 2.0])["ks_distance"] == 0.0
    assert compare_histories([1.0, 2.0], [5.0, 6.0])["ks_distance"] == 1.0


def test_an_off_policy_learner_resumes_with_its_replay_buffer(tmp_path):
    """SAC (hopper_sac): the replay buffer is saved with the model and loaded
    again, so a resumed chunk samples from every transition seen so far."""
    from stable_baselines3 import SAC

    def run(*args):
        cmd = [sys.executable, str(SCRIPT), "hopper_sac", "--snapshot-every", "200", "--hyper", "buffer_size=1000",
               "--hyper", "learning_starts=250",
               "--state", str(tmp_path / "state"), "--snapshots", str(tmp_path / "snap"), *args]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
        return json.loads(done.stdout.strip().splitlines()[-1])

    assert run("--until-steps", "300")["env_steps"] == 300
    second = run("--until-steps", "600")
    assert (second["resumed"], second["from_steps"], second["env_steps"]) == (True, 300, 600)
    state = tmp_path / "state" / "hopper_sac"
    model = SAC.load(str(state / "model.zip"), device="cpu")
    model.load_replay_buffer(str(state / "replay_buffer.pkl"))
    assert model.replay_buffer.size() == 600 and model.num_timesteps == 600
    assert model._n_updates > 0  # trained after learning_starts, across the stop
    log = json.loads((tmp_path / "snap" / "hopper_sac" / "log.json").read_text())
    assert (log["task"], log["learner"], log["algo"]) == ("hopper", "hopper_sac", "sac")
    assert log["hyperparameters"]["buffer_size"] == 1000
    assert [s["env_steps"] for s in log["snapshots"]] == [0, 200, 400, 600]


def test_a_recording_learner_keeps_every_episode_it_ran_and_they_replay_exactly(tmp_path):
    """hopper_history (SAC, recording): over a stop and a SIGKILL, the history
    holds each finished episode once, in training order, with the snapshot that
    was acting; replaying its seed and actions in the SimTask gives the
    learner's own return, bit for bit."""
    import signal
    import time

    from oil_nodes.sim import make_task
    from oil_nodes.sim.learning_history import SEED0, chunk_files, read_history, replay

    # learning_starts past the budget: uniform actions and no gradient steps, so it runs fast; what
    # is recorded does not depend on which policy acts.
    base = [sys.executable, str(SCRIPT), "hopper_history", "--snapshot-every", "200",
            "--hyper", "learning_starts=5000", "--state", str(tmp_path / "state"), "--snapshots", str(tmp_path / "snap")]

    def run(*args):
        done = subprocess.run([*base, *args], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
        return json.loads(done.stdout.strip().splitlines()[-1])

    folder = tmp_path / "snap" / "hopper_history"
    run("--until-steps", "400")
    # Killed (no polite signal) during its second chunk, once a chunk past the saved state exists or not:
    # whatever it wrote after its last saved state is redone.
    proc = subprocess.Popen([*base, "--until-steps", "5000"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while len(chunk_files(folder)) < 5 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    final = run("--until-steps", "1200")
    assert final["resumed"] and final["env_steps"] == 1200
    state = json.loads((tmp_path / "state" / "hopper_history" / "state.json").read_text())
    assert [p.name for p in chunk_files(folder)] == [f"chunk_{i:04d}.npz" for i in range(state["next_chunk"])]
    episodes = list(read_history(folder))
    log = json.loads((folder / "log.json").read_text())
    assert log["history"] and len(episodes) > 10
    # Seeds rise; a stop drops the episode it was in, a kill the ones since the saved state.
    seeds = [e.seed for e in episodes]
    assert seeds == sorted(set(seeds)) and seeds[0] == SEED0 and seeds[-1] < SEED0 + state["next_episode"]
    assert all(b.start_step >= a.start_step + a.length for a, b in zip(episodes, episodes[1:]))
    assert episodes[-1].start_step + episodes[-1].length <= 1200
    assert [e.snapshot for e in episodes] == sorted(e.snapshot for e in episodes)
    assert all(e.snapshot < len(log["snapshots"]) for e in episodes)
    assert all(e.actions.dtype == np.float16 and e.actions.shape == (e.length, 3) for e in episodes)
    task = make_task("hopper")
    for e in episodes:
        ret, steps, result = 0.0, 0, None
        for action in replay(task, e):
            result = task.step(action)
            ret, steps = ret + result.reward, steps + 1
        assert (ret, steps, result.terminated) == (e.episode_return, e.length, e.terminated), e.seed
    task.close()


def test_a_recording_learner_resumes_on_a_fresh_machine_from_what_is_committed(tmp_path):
    """Without out/ (another machine, a fresh clone), a recording SAC learner
    resumes from learners/<name>/resume/: its networks and optimiser moments
    as they were saved, and its replay buffer refilled from the history."""
    import shutil

    import torch
    from safetensors.torch import load_file as load_torch

    from oil_nodes.sim.learning_history import read_history

    def run(*args):
        cmd = [sys.executable, str(SCRIPT), "hopper_history", "--snapshot-every", "150", "--hyper",
               "learning_starts=150", "--state", str(tmp_path / "state"), "--snapshots", str(tmp_path / "snap"), *args]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
        return json.loads(done.stdout.strip().splitlines()[-1]), done.stderr

    run("--until-steps", "300")
    resume = tmp_path / "snap" / "hopper_history" / "resume"
    saved = load_torch(str(resume / "state.safetensors"))
    assert any(k.startswith("optim.critic.") for k in saved) and "log_ent_coef" in saved
    shutil.rmtree(tmp_path / "state")
    recorded = sum(e.length for e in read_history(tmp_path / "snap" / "hopper_history"))
    # Stop before any new step, so the restored model is what was saved.
    out, err = run("--until-steps", "300")
    assert (out["resumed"], out["from_steps"], out["env_steps"]) == (True, 300, 300)
    assert f"({recorded} transitions replayed into the buffer)" in err
    from stable_baselines3 import SAC

    model = SAC.load(str(tmp_path / "state" / "hopper_history" / "model.zip"), device="cpu")
    for key, value in model.policy.state_dict().items():
        torch.testing.assert_close(value, saved[f"policy.{key}"], rtol=0, atol=0)
    moments = model.critic.optimizer.state_dict()["state"]
    torch.testing.assert_close(moments[0]["exp_avg"], saved["optim.critic.0.exp_avg"], rtol=0, atol=0)
    assert model.num_timesteps == 300 and model._n_updates > 0
