"""Online learners for the locomotion benchmarks: one seeded stable-baselines3
run per task, trained in resumable chunks, leaving a learning history.

Usage (from the repository root, after ``. scripts/env.sh``)::

    python benchmarks/learners.py hopper                      # to the task's budget
    python benchmarks/learners.py hopper --until-steps 300000 # a chunk, by steps
    python benchmarks/learners.py hopper --chunk-s 3600       # a chunk, by wall clock
    python benchmarks/learners.py --status                    # where every learner stands

Run it again with the same task and it picks up where it stopped.

What it keeps, and where:

* ``out/learners/<task>/`` (not committed): what resuming needs. The
  stable-baselines3 model (``model.zip``, optimiser state included), the
  ``VecNormalize`` statistics (``vecnormalize.pkl``), the replay buffer for an
  off-policy learner (``replay_buffer.pkl``) and ``state.json`` (episodes
  finished since the last snapshot, the next snapshot's index, wall time so
  far). These are stable-baselines3's own pickle-based formats; they never
  leave ``out/``.
* ``learners/<task>/`` (committed): the learning history.
  ``snapshot_NNNN.safetensors`` holds the actor at that point of training
  (weights in float16, to keep a task within a few MB) and the observation
  normaliser's mean and variance as they were then (float64). Rollouts that
  regenerate corpora must use these float16-rounded weights.
  ``log.json`` lists every snapshot: its env step, the wall time so far, and
  every training episode (return and length, from stable-baselines3's
  ``Monitor``, so undiscounted raw reward) that finished since the previous
  snapshot. Snapshot 0 is the untrained policy at step 0. The episodes that
  the learner ran *after* snapshot k are those listed under snapshot k + 1.

The ``*_history`` learners (``hopper_history``, ``walker2d_history``,
``halfcheetah_history``: SAC; ``ant_history``: the ant's PPO) also record
every episode they run, exploration included, in training order:
``learners/<name>/history/chunk_NNNN.npz`` (committed), one chunk per saved
state, each episode's reset seed and executed actions, from which
``SimTask`` replays it exactly (format: ``oil_nodes.sim.learning_history``).
That record is COIL's ``final`` corpus. They act with float16-rounded actions
so that the record is exact at 2 bytes an action.

A chunk is saved at every snapshot and when it ends, so killing a learner
loses at most one snapshot interval. An interrupted run resumes from its last
saved state; snapshots past that state (written just before the kill) are
written again. A resumed run is seeded (seed + number of chunks before it) but
is not bit-for-bit the run an uninterrupted chunk would have made: PPO's
rollout and the episode in progress are dropped at the stop.

Why PPO: measured on this machine kind (2 cores, stable-baselines3 2.9,
Hopper-v5, one env, CPU, 256x256 nets) SAC runs 31 env steps/s (1M steps in
8.8 h), TD3 41/s, PPO 332/s (1M in 48 min). The COIL paper's learning
histories come from SAC; ours come from PPO because only PPO fits a 1M-step
budget in about an hour per task here. PPO's history is also one policy
improving step by step, which is what COIL's "neighbouring policies" assume.
The hyperparameters are rl-baselines3-zoo's tuned PPO settings for the
MuJoCo v4 tasks (same model XML as v5), with ``VecNormalize`` on the
observations only: the zoo's published PPO agents for Hopper-v3 (2410 +- 10)
and Walker2d-v3 (3572 +- 808) were trained with ``norm_reward=False``. A first
hopper run that also normalised rewards sat at 1000 (standing still for the
alive bonus) from 50k to 400k steps.

Ant: Ant-v5's default observation includes 78 contact-force entries
(``cfrc_ext``, 105 dims in all). We build it with
``include_cfrc_ext_in_observation=False`` (27 dims: qpos without x, y, and
qvel), as gym's Ant-v4 and most published results on v4 do, and because a
robot does not publish those forces. The task spec in ``config/ant.yaml``
assembles the same 27.

Torch runs one thread per process; run at most one or two learners at a time
on a 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from oil_nodes.atomic import write_text, write_with

ROOT = Path(__file__).resolve().parent.parent
FORMAT = "oil-learner-snapshot/1"


# --------------------------------------------------------------------------
# The learners, one row per task.


@dataclass(frozen=True)
class Learner:
    task: str
    env_id: str
    algo: str  # "ppo" or "sac"
    budget_steps: int
    hyper: dict[str, Any]  # stable-baselines3 constructor arguments
    net: tuple[int, ...] = (256, 256)
    log_std_init: float = -2.0
    activation: str = "relu"  # or "tanh" (stable-baselines3's default)
    ortho_init: bool = False
    norm_obs: bool = True  # VecNormalize on the observations (PPO; the zoo's SAC runs without)
    norm_reward: bool = False
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    snapshot_every: int = 50_000
    notes: str = ""
    name: str = ""  # the learner's folder name under learners/ and out/learners/ (default: task)
    record_history: bool = False  # keep every episode it runs (HistoryRecorder) under learners/<name>/history/

    @property
    def key(self) -> str:
        return self.name or self.task


# rl-baselines3-zoo's tuned PPO values (hyperparams/ppo.yml, the MuJoCo v4
# entries), with ReLU 256x256 policy and value nets, log_std_init -2 and no
# orthogonal init; gamma also sets VecNormalize's reward discount.
_ZOO_HOPPER = dict(
    n_steps=512, batch_size=32, gamma=0.999, learning_rate=9.80828e-05,
    ent_coef=0.00229519, clip_range=0.2, n_epochs=5, gae_lambda=0.99,
    max_grad_norm=0.7, vf_coef=0.835671,
)
_ZOO_WALKER = dict(
    n_steps=512, batch_size=32, gamma=0.99, learning_rate=5.05041e-05,
    ent_coef=0.000585045, clip_range=0.1, n_epochs=20, gae_lambda=0.95,
    max_grad_norm=1.0, vf_coef=0.871923,
)
# stable-baselines3's PPO defaults, written out (the zoo's PPO entry for Ant
# keeps them: its published Ant-v3 agent scores 2934 +- 1271 after 1M steps).
_SB3_DEFAULTS = dict(
    n_steps=2048, batch_size=64, gamma=0.99, learning_rate=3e-4, ent_coef=0.0,
    clip_range=0.2, n_epochs=10, gae_lambda=0.95, max_grad_norm=0.5, vf_coef=0.5,
)
_ZOO_HALFCHEETAH = dict(
    n_steps=512, batch_size=64, gamma=0.98, learning_rate=2.0633e-05,
    ent_coef=0.000401762, clip_range=0.1, n_epochs=20, gae_lambda=0.92,
    max_grad_norm=0.8, vf_coef=0.58096,
)

# rl-baselines3-zoo's SAC values for the MuJoCo tasks (hyperparams/sac.yml):
# 256x256 ReLU actor and critics, automatic entropy, no normalisation.
_ZOO_SAC = dict(learning_starts=10_000, buffer_size=1_000_000, batch_size=256, learning_rate=3e-4,
                gamma=0.99, tau=0.005, train_freq=1, gradient_steps=1, ent_coef="auto")

LEARNERS: dict[str, Learner] = {
    "hopper": Learner("hopper", "Hopper-v5", "ppo", 1_000_000, _ZOO_HOPPER),
    "walker2d": Learner("walker2d", "Walker2d-v5", "ppo", 1_000_000, _ZOO_WALKER),
    # The zoo's HalfCheetah-v3 agent reaches 5836 +- 172 after 1M steps: D4RL 49.3,
    # just short of the 50 wanted, so this one runs 2M.
    "halfcheetah": Learner("halfcheetah", "HalfCheetah-v5", "ppo", 2_000_000, _ZOO_HALFCHEETAH),
    "ant": Learner(
        "ant", "Ant-v5", "ppo", 2_000_000, _SB3_DEFAULTS, net=(64, 64), log_std_init=0.0,
        activation="tanh", ortho_init=True, env_kwargs={"include_cfrc_ext_in_observation": False},
        notes="stable-baselines3's PPO defaults (64x64 tanh, orthogonal init), as the zoo's Ant entry",
    ),
    # The off-policy alternative, for a task whose PPO expert falls short: SAC, as
    # the COIL paper's learners; about 31 env steps/s here (1M steps: 8.8 h), so
    # it runs over several sessions, resuming with its replay buffer.
    "hopper_sac": Learner("hopper", "Hopper-v5", "sac", 1_000_000, _ZOO_SAC, norm_obs=False, name="hopper_sac"),
    "walker2d_sac": Learner("walker2d", "Walker2d-v5", "sac", 1_000_000, _ZOO_SAC, norm_obs=False,
                            name="walker2d_sac"),
    "halfcheetah_sac": Learner("halfcheetah", "HalfCheetah-v5", "sac", 1_000_000, _ZOO_SAC, norm_obs=False,
                               name="halfcheetah_sac"),
    "ant_sac": Learner("ant", "Ant-v5", "sac", 1_000_000, _ZOO_SAC, norm_obs=False, name="ant_sac",
                       env_kwargs={"include_cfrc_ext_in_observation": False}),
    # The same learners again, recording every episode they run: their histories are the
    # ``final`` corpora (COIL's setting: one online run's trajectory buffer, in training
    # order). New runs, so that the snapshots the other corpora are rolled from stay as they are.
    **{f"{t}_history": Learner(t, env, "sac", 1_000_000, _ZOO_SAC, norm_obs=False, name=f"{t}_history",
                               record_history=True)
       for t, env in (("hopper", "Hopper-v5"), ("walker2d", "Walker2d-v5"), ("halfcheetah", "HalfCheetah-v5"))},
    "ant_history": Learner(
        "ant", "Ant-v5", "ppo", 2_000_000, _SB3_DEFAULTS, net=(64, 64), log_std_init=0.0, activation="tanh",
        ortho_init=True, env_kwargs={"include_cfrc_ext_in_observation": False}, name="ant_history",
        record_history=True, notes="the ant's PPO learner, recording its history",
    ),
}


# --------------------------------------------------------------------------
# Files.


def actor_tensors(model) -> dict[str, np.ndarray]:
    """The actor as named arrays: hidden layers ``pi.<i>.weight/bias`` and the
    mean head ``mean.weight/bias``; then PPO's state-independent ``log_std``
    (mean = mean(f(... f(pi.0(obs)))), action ~ N(mean, exp(log_std)), clipped
    to the box) or SAC's log-std head ``log_std.weight/bias`` (action =
    tanh(N(mean, exp(clamp(log_std, -20, 2)))))."""
    if hasattr(model, "actor") and hasattr(model.actor, "latent_pi"):  # SAC
        actor = model.actor
        out: dict[str, np.ndarray] = {}
        linears = [m for m in actor.latent_pi if hasattr(m, "weight")]
        for i, layer in enumerate(linears):
            out[f"pi.{i}.weight"] = layer.weight.detach().cpu().numpy()
            out[f"pi.{i}.bias"] = layer.bias.detach().cpu().numpy()
        for name, layer in (("mean", actor.mu), ("log_std", actor.log_std)):
            out[f"{name}.weight"] = layer.weight.detach().cpu().numpy()
            out[f"{name}.bias"] = layer.bias.detach().cpu().numpy()
        return out
    policy = model.policy
    out: dict[str, np.ndarray] = {}
    linears = [m for m in policy.mlp_extractor.policy_net if hasattr(m, "weight")]
    for i, layer in enumerate(linears):
        out[f"pi.{i}.weight"] = layer.weight.detach().cpu().numpy()
        out[f"pi.{i}.bias"] = layer.bias.detach().cpu().numpy()
    out["mean.weight"] = policy.action_net.weight.detach().cpu().numpy()
    out["mean.bias"] = policy.action_net.bias.detach().cpu().numpy()
    out["log_std"] = policy.log_std.detach().cpu().numpy()
    return out


def write_snapshot(path: Path, model, vecnorm, learner: Learner, index: int, steps: int) -> None:
    from safetensors.numpy import save_file

    tensors = {k: v.astype(np.float16) for k, v in actor_tensors(model).items()}
    if learner.norm_obs:
        tensors["obs_mean"] = np.asarray(vecnorm.obs_rms.mean, dtype=np.float64)
        tensors["obs_var"] = np.asarray(vecnorm.obs_rms.var, dtype=np.float64)
    else:  # the identity: mean 0, variance 1, epsilon 0, no clip
        tensors["obs_mean"] = np.zeros(model.observation_space.shape, dtype=np.float64)
        tensors["obs_var"] = np.ones(model.observation_space.shape, dtype=np.float64)
    space = model.action_space
    meta = {
        "format": FORMAT,
        "task": learner.task,
        "env_id": learner.env_id,
        "env_kwargs": json.dumps(learner.env_kwargs, sort_keys=True),
        "algo": learner.algo,
        "index": str(index),
        "env_steps": str(steps),
        "activation": learner.activation,
        "obs_clip": repr(float(vecnorm.clip_obs)) if learner.norm_obs else "none",
        "obs_epsilon": repr(float(vecnorm.epsilon)) if learner.norm_obs else "0.0",
        "action_low": json.dumps([float(x) for x in space.low]),
        "action_high": json.dumps([float(x) for x in space.high]),
    }
    write_with(path, lambda p: save_file(tensors, str(p), metadata=meta))


# --------------------------------------------------------------------------
# The run.


class _History:
    """The committed log plus the resumable state: what the callback appends to."""

    def __init__(self, learner: Learner, state_dir: Path, snap_dir: Path):
        self.learner, self.state_dir, self.snap_dir = learner, state_dir, snap_dir
        self.log_path = snap_dir / "log.json"
        self.state_path = state_dir / "state.json"
        self.resume_dir = snap_dir / "resume"  # the committed state of a recording learner
        # out/'s state where this machine has it; else the committed one (another machine, a fresh clone).
        self.from_committed = not self.state_path.exists() and (self.resume_dir / "state.json").exists()
        source = self.resume_dir / "state.json" if self.from_committed else self.state_path
        state = json.loads(source.read_text()) if source.exists() else {}
        self.num_timesteps = int(state.get("num_timesteps", 0))
        self.next_index = int(state.get("next_index", 0))
        self.pending_returns: list[float] = state.get("pending_returns", [])
        self.pending_lengths: list[int] = state.get("pending_lengths", [])
        self.wall_s = float(state.get("wall_s", 0.0))
        self.chunks = int(state.get("chunks", 0))
        # The recorded history (record_history): episodes and chunk files written so far.
        self.next_episode = int(state.get("next_episode", 0))
        self.next_chunk = int(state.get("next_chunk", 0))
        self.recorder = None  # the HistoryRecorder, once the env is made
        if learner.record_history:
            from oil_nodes.sim.learning_history import chunk_files

            if not state and chunk_files(snap_dir):
                raise SystemExit(f"{learner.key}: {snap_dir}/history/ holds a history but there is no state to go on "
                                 f"from ({self.state_path} or {self.resume_dir}/state.json): commit resume/ with "
                                 f"the history, or remove the history to start over")
            for stale in chunk_files(snap_dir)[self.next_chunk:]:  # written after the saved state
                stale.unlink()
        log = json.loads(self.log_path.read_text()) if self.log_path.exists() else None
        snapshots = log["snapshots"] if log else []
        # Snapshots written after the last saved state (a kill in between) are redone.
        self.snapshots: list[dict[str, Any]] = snapshots[: self.next_index]
        if len(self.snapshots) < self.next_index:
            raise SystemExit(f"{learner.key}: the state in {state_dir} is at snapshot {self.next_index}, but "
                             f"{self.log_path} lists {len(self.snapshots)}: the snapshots and the state must "
                             f"come from the same run (commit learners/ before the state moves on)")

    def log_document(self) -> dict[str, Any]:
        ln = self.learner
        return {
            "task": ln.task,
            "learner": ln.key,
            "env_id": ln.env_id,
            "env_kwargs": ln.env_kwargs,
            "algo": ln.algo,
            "library": "stable-baselines3",
            "hyperparameters": {**ln.hyper, "net": list(ln.net), "activation": ln.activation,
                                "ortho_init": ln.ortho_init, "log_std_init": ln.log_std_init,
                                "normalize": f"VecNormalize(norm_obs={ln.norm_obs}, norm_reward={ln.norm_reward})",
                                "seed": ln.seed},
            "budget_steps": ln.budget_steps,
            "snapshot_every": ln.snapshot_every,
            "notes": ln.notes,
            "history": "history/chunk_NNNN.npz (oil_nodes.sim.learning_history)" if ln.record_history else None,
            "snapshots": self.snapshots,
        }

    def snapshot(self, model, vecnorm, steps: int, wall_s: float) -> None:
        index = self.next_index
        name = f"snapshot_{index:04d}.safetensors"
        write_snapshot(self.snap_dir / name, model, vecnorm, self.learner, index, steps)
        self.snapshots.append({
            "index": index,
            "file": name,
            "env_steps": int(steps),
            "wall_s": round(wall_s, 1),
            "episodes_since_previous": len(self.pending_returns),
            "returns_since_previous": [round(r, 3) for r in self.pending_returns],
            "lengths_since_previous": list(self.pending_lengths),
        })
        self.pending_returns, self.pending_lengths = [], []
        self.next_index += 1
        if self.recorder is not None:  # the policy that acts from here on
            self.recorder.snapshot = index
        write_text(self.log_path, json.dumps(self.log_document(), indent=1) + "\n")

    def save_state(self, model, vecnorm, wall_s: float) -> None:
        write_with(self.state_dir / "model.zip", lambda p: model.save(str(p)))
        write_with(self.state_dir / "vecnormalize.pkl", lambda p: vecnorm.save(str(p)))
        if hasattr(model, "replay_buffer") and model.replay_buffer is not None:
            write_with(self.state_dir / "replay_buffer.pkl", lambda p: model.save_replay_buffer(str(p)))
        if self.recorder is not None:
            from oil_nodes.sim.learning_history import chunk_path, write_chunk

            write_chunk(chunk_path(self.snap_dir, self.next_chunk), self.recorder.flush(),
                        int(np.prod(model.action_space.shape)))
            self.next_chunk += 1
            self.next_episode = self.recorder.next_episode
        state = {
            "num_timesteps": int(model.num_timesteps),
            "next_index": self.next_index,
            "pending_returns": self.pending_returns,
            "pending_lengths": self.pending_lengths,
            "wall_s": wall_s,
            "chunks": self.chunks,
            "next_episode": self.next_episode,
            "next_chunk": self.next_chunk,
        }
        if self.recorder is not None:  # beside the history it belongs to, so a commit holds both
            export_resume(self.resume_dir, model, vecnorm, state)
        write_text(self.state_path, json.dumps(state) + "\n")


def _history_recorder():
    import gymnasium as gym

    from oil_nodes.sim.learning_history import SEED0, RecordedEpisode

    class HistoryRecorder(gym.Wrapper):
        """Keeps every episode the learner runs (``oil_nodes.sim.learning_history``):
        resets with its own seed sequence, executes actions rounded to float16 and
        records them. ``flush()`` hands over the episodes finished since the last one."""

        def __init__(self, env, next_episode: int, steps: int):
            super().__init__(env)
            self.next_episode, self.steps = next_episode, steps
            self.snapshot, self.wall_s = 0, 0.0  # set by the learner's callback
            self.finished: list[RecordedEpisode] = []
            self._start: tuple[int, int, int] | None = None  # (seed, start step, snapshot)
            self._actions: list[np.ndarray] = []
            self._return = 0.0

        def reset(self, **kwargs):
            kwargs.pop("seed", None)
            seed = SEED0 + self.next_episode
            self.next_episode += 1
            self._start, self._actions, self._return = (seed, self.steps, self.snapshot), [], 0.0
            return self.env.reset(seed=seed, **kwargs)

        def step(self, action):
            executed = np.asarray(action, dtype=np.float32).astype(np.float16)
            obs, reward, terminated, truncated, info = self.env.step(executed.astype(np.float64))
            self.steps += 1
            self._actions.append(executed)
            self._return += float(reward)
            if (terminated or truncated) and self._start is not None:
                seed, start, snap = self._start
                self.finished.append(RecordedEpisode(seed, start, snap, len(self._actions), self._return,
                                                     bool(terminated), self.wall_s, np.stack(self._actions)))
                self._start = None
            return obs, reward, terminated, truncated, info

        def flush(self) -> list[RecordedEpisode]:
            out, self.finished = self.finished, []
            return out

    return HistoryRecorder


# --------------------------------------------------------------------------
# The committed state of a recording learner: ``learners/<name>/resume/``.
#
# out/ does not outlive a machine, and a 1M-step SAC run takes several
# sessions of this machine kind. The replay buffer (most of the state: 170 MB
# for walker2d at 1M steps) is the recorded history, replayed; the rest (the
# networks, their optimisers' moments, the entropy coefficient, VecNormalize's
# statistics) is a few MB of safetensors, written with every saved state. Not
# the stable-baselines3 zip: that is a pickle, and nothing committed is loaded
# through pickle. What a rebuilt run lacks: the transitions of the episodes
# that stops cut short (in the buffer, not in the history), and the buffer
# holds the float16-rounded actions the env executed.


def _optimizers(model) -> dict[str, Any]:
    if hasattr(model, "actor") and hasattr(model, "critic"):  # SAC
        out = {"actor": model.actor.optimizer, "critic": model.critic.optimizer}
        if getattr(model, "ent_coef_optimizer", None) is not None:
            out["ent_coef"] = model.ent_coef_optimizer
        return out
    return {"policy": model.policy.optimizer}


def export_resume(folder: Path, model, vecnorm, state: dict[str, Any]) -> None:
    import torch
    from safetensors.torch import save_file

    tensors = {f"policy.{k}": v.detach().cpu().contiguous() for k, v in model.policy.state_dict().items()}
    if getattr(model, "log_ent_coef", None) is not None:
        tensors["log_ent_coef"] = model.log_ent_coef.detach().cpu().clone()
    for name, opt in _optimizers(model).items():
        for pid, slots in opt.state_dict()["state"].items():
            for slot, value in slots.items():
                tensors[f"optim.{name}.{pid}.{slot}"] = torch.as_tensor(value).detach().cpu().clone()
    rms = getattr(vecnorm, "obs_rms", None)  # VecNormalize keeps none with norm_obs=False
    if rms is not None:
        tensors.update({"obs_rms.mean": torch.as_tensor(rms.mean), "obs_rms.var": torch.as_tensor(rms.var),
                        "obs_rms.count": torch.as_tensor(float(rms.count), dtype=torch.float64)})
    meta = {"n_updates": str(int(getattr(model, "_n_updates", 0)))}
    write_with(folder / "state.safetensors", lambda p: save_file(tensors, str(p), metadata=meta))
    write_text(folder / "state.json", json.dumps(state) + "\n")


def restore_resume(folder: Path, model, vecnorm, learner: Learner, snap_dir: Path) -> int:
    """Load ``export_resume``'s state into a freshly built ``model`` and, for an
    off-policy learner, refill its replay buffer by replaying the history.
    Returns the transitions put back in the buffer."""
    import gymnasium as gym
    import torch
    from safetensors import safe_open

    from oil_nodes.sim.learning_history import read_history

    with safe_open(str(folder / "state.safetensors"), framework="pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
        meta = f.metadata()
    model.policy.load_state_dict({k[len("policy."):]: v for k, v in tensors.items() if k.startswith("policy.")})
    if "log_ent_coef" in tensors:
        with torch.no_grad():
            model.log_ent_coef.copy_(tensors["log_ent_coef"])
    for name, opt in _optimizers(model).items():
        saved = opt.state_dict()
        prefix = f"optim.{name}."
        slots: dict[int, dict[str, Any]] = {}
        for key, value in tensors.items():
            if key.startswith(prefix):
                pid, slot = key[len(prefix):].split(".", 1)
                slots.setdefault(int(pid), {})[slot] = value
        saved["state"] = slots
        opt.load_state_dict(saved)
    if "obs_rms.mean" in tensors:
        rms = vecnorm.obs_rms
        rms.mean, rms.var = tensors["obs_rms.mean"].numpy().copy(), tensors["obs_rms.var"].numpy().copy()
        rms.count = float(tensors["obs_rms.count"])
    model._n_updates = int(meta.get("n_updates", 0))
    state = json.loads((folder / "state.json").read_text())
    model.num_timesteps = int(state["num_timesteps"])
    buffer = getattr(model, "replay_buffer", None)
    if buffer is None:
        return 0
    env = gym.make(learner.env_id, **learner.env_kwargs)
    filled = 0
    for ep in read_history(snap_dir):
        obs, _ = env.reset(seed=ep.seed)
        for action in ep.actions:
            executed = action.astype(np.float64)
            next_obs, reward, terminated, truncated, _ = env.step(executed)
            buffer.add(obs[None], next_obs[None], model.policy.scale_action(executed[None]), np.array([reward]),
                       np.array([terminated or truncated]), [{"TimeLimit.truncated": truncated and not terminated}])
            obs, filled = next_obs, filled + 1
    env.close()
    return filled


def _make_env(learner: Learner, seed: int, recorder: dict | None = None):
    """The learner's vectorised env (one env). With ``recorder`` (``next_episode``
    and ``steps``) the env is wrapped in a HistoryRecorder, put in ``recorder["env"]``."""
    import gymnasium as gym
    from stable_baselines3.common.env_util import make_vec_env

    def make():
        env = gym.make(learner.env_id, **learner.env_kwargs)
        if recorder is not None:
            env = recorder["env"] = _history_recorder()(env, recorder["next_episode"], recorder["steps"])
        return env

    return make_vec_env(make, n_envs=1, seed=seed)


def build_model(learner: Learner, vecnorm, seed: int, **overrides):
    """A fresh stable-baselines3 model for ``learner`` (``overrides``: constructor
    arguments to change, for tests)."""
    import torch
    from stable_baselines3 import PPO, SAC

    activation = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}[learner.activation]
    if learner.algo == "sac":
        return SAC("MlpPolicy", vecnorm, seed=seed, device="cpu", verbose=0, **{**learner.hyper, **overrides},
                   policy_kwargs=dict(net_arch=list(learner.net), activation_fn=activation))
    return PPO(
        "MlpPolicy", vecnorm, seed=seed, device="cpu", verbose=0, **{**learner.hyper, **overrides},
        policy_kwargs=dict(log_std_init=learner.log_std_init, ortho_init=learner.ortho_init,
                           activation_fn=activation, net_arch=dict(pi=list(learner.net), vf=list(learner.net))),
    )


def _callback(history: _History, vecnorm, chunk_s: float | None, wall0: float, t0: float):
    from stable_baselines3.common.callbacks import BaseCallback

    class Snapshots(BaseCallback):
        """Logs finished episodes, snapshots every ``snapshot_every`` steps, stops a chunk."""

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    history.pending_returns.append(float(info["episode"]["r"]))
                    history.pending_lengths.append(int(info["episode"]["l"]))
            steps = self.model.num_timesteps
            wall = wall0 + time.monotonic() - t0
            if history.recorder is not None:
                history.recorder.wall_s = wall
            if steps >= history.next_index * history.learner.snapshot_every:
                history.snapshot(self.model, vecnorm, steps, wall)
                history.save_state(self.model, vecnorm, wall)
            # learn() itself stops at ``until``, after training on the last rollout.
            return chunk_s is None or time.monotonic() - t0 < chunk_s

    return Snapshots()


def train(learner: Learner, until: int, chunk_s: float | None, state_root: Path, snap_root: Path) -> dict[str, Any]:
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    state_dir, snap_dir = state_root / learner.key, snap_root / learner.key
    state_dir.mkdir(parents=True, exist_ok=True)
    snap_dir.mkdir(parents=True, exist_ok=True)
    history = _History(learner, state_dir, snap_dir)
    seed = learner.seed + history.chunks  # a resumed chunk draws fresh, still seeded, randomness
    resumed = (state_dir / "model.zip").exists() and history.state_path.exists()
    recorder = None
    if learner.record_history:
        recorder = {"next_episode": history.next_episode, "steps": history.num_timesteps}
    env = _make_env(learner, seed, recorder)
    history.recorder = recorder["env"] if recorder else None
    if history.recorder is not None:
        history.recorder.snapshot = max(history.next_index - 1, 0)
    if resumed:
        vecnorm = VecNormalize.load(str(state_dir / "vecnormalize.pkl"), env)
        vecnorm.training, vecnorm.norm_reward = True, learner.norm_reward
        model = {"ppo": PPO, "sac": SAC}[learner.algo].load(str(state_dir / "model.zip"), env=vecnorm, device="cpu")
        if (state_dir / "replay_buffer.pkl").exists():
            model.load_replay_buffer(str(state_dir / "replay_buffer.pkl"))
        model.set_random_seed(seed)
    else:
        vecnorm = VecNormalize(env, norm_obs=learner.norm_obs, norm_reward=learner.norm_reward,
                               gamma=learner.hyper["gamma"])
        model = build_model(learner, vecnorm, seed)
        if history.from_committed:
            refilled = restore_resume(history.resume_dir, model, vecnorm, learner, snap_dir)
            print(f"{learner.key}: resumed from {history.resume_dir} at {model.num_timesteps} steps "
                  f"({refilled} transitions replayed into the buffer)", file=sys.stderr)
            resumed = True
    start = int(model.num_timesteps)
    t0, wall0 = time.monotonic(), history.wall_s
    if history.next_index == 0:  # the untrained policy, step 0
        history.snapshot(model, vecnorm, 0, wall0)
        history.save_state(model, vecnorm, wall0)
    if start < until:
        callback = _callback(history, vecnorm, chunk_s, wall0, t0)
        model.learn(total_timesteps=until - start, callback=callback, reset_num_timesteps=False)
    history.chunks += 1
    wall = wall0 + time.monotonic() - t0
    history.save_state(model, vecnorm, wall)
    steps = int(model.num_timesteps)
    rate = (steps - start) / max(time.monotonic() - t0, 1e-9)
    return {"learner": learner.key, "task": learner.task, "resumed": resumed, "from_steps": start, "env_steps": steps,
            "steps_per_s": round(rate, 1), "snapshots": history.next_index, "wall_s": round(wall, 1)}


def status(state_root: Path, snap_root: Path) -> list[dict[str, Any]]:
    rows = []
    for task, learner in LEARNERS.items():
        log_path = snap_root / task / "log.json"
        if not log_path.exists():
            rows.append({"task": task, "snapshots": 0})
            continue
        snaps = json.loads(log_path.read_text())["snapshots"]
        last = snaps[-1]
        recent = [r for s in snaps[-2:] for r in s["returns_since_previous"]][-20:]
        state_path = state_root / task / "state.json"
        state = json.loads(state_path.read_text()) if state_path.exists() else {}
        rows.append({
            "task": task, "snapshots": len(snaps), "snapshot_steps": last["env_steps"],
            "state_steps": state.get("num_timesteps"), "budget": learner.budget_steps,
            "wall_s": state.get("wall_s", last["wall_s"]),
            "recent_train_return": round(float(np.mean(recent)), 1) if recent else None,
        })
    return rows


# Seeds of the evaluation: every snapshot on SELECT_SEEDS (deterministic
# actions); the best of them, the expert, again on HELD_OUT_SEEDS, which no
# choice was made on.
SELECT_SEEDS = tuple(range(5))
HELD_OUT_SEEDS = tuple(range(1000, 1020))


def evaluate_learners(snap_root: Path, tasks: list[str]) -> dict[str, Any]:
    """Every committed snapshot's return and D4RL-normalized score (in-process,
    through the task spec, as served), and the expert's over held-out seeds."""
    from oil_nodes.sim import evaluate, make_task
    from oil_nodes.snapshots import load_snapshot

    out: dict[str, Any] = {}
    for task_name in tasks:  # learner names
        log_path = snap_root / task_name / "log.json"
        if not log_path.exists():
            continue
        log = json.loads(log_path.read_text())
        task = make_task(log["task"])
        rows = []
        for entry in log["snapshots"]:
            snap = load_snapshot(snap_root / task_name / entry["file"])
            summary = evaluate(task, snap.act_fn(), seeds=SELECT_SEEDS)
            rows.append({"index": entry["index"], "env_steps": entry["env_steps"],
                         "return": round(summary.mean, 2), "return_std": round(summary.std, 2),
                         "normalized_score": round(summary.normalized_score, 2)})
        best = max(rows, key=lambda r: r["return"])
        expert = load_snapshot(snap_root / task_name / log["snapshots"][best["index"]]["file"])
        held_out = evaluate(task, expert.act_fn(), seeds=HELD_OUT_SEEDS)
        task.close()
        snaps = log["snapshots"]
        wall = snaps[-1]["wall_s"]
        out[task_name] = {
            "task": log["task"], "env_id": log["env_id"], "env_kwargs": log["env_kwargs"], "algo": log["algo"],
            "library": log["library"], "hyperparameters": log["hyperparameters"],
            "budget_steps": log["budget_steps"], "env_steps": snaps[-1]["env_steps"],
            "finished": snaps[-1]["env_steps"] >= log["budget_steps"],
            "training_wall_s": wall, "training_core_hours": round(wall / 3600.0, 3),
            "steps_per_s": round(snaps[-1]["env_steps"] / wall, 1) if wall else None,
            "training_episodes": sum(s["episodes_since_previous"] for s in snaps),
            "snapshots": rows,
            "select_seeds": list(SELECT_SEEDS),
            "expert": {"index": best["index"], "env_steps": best["env_steps"], "seeds": list(HELD_OUT_SEEDS),
                       "return": round(held_out.mean, 2), "return_std": round(held_out.std, 2),
                       "normalized_score": round(held_out.normalized_score, 2)},
        }
    return out


def compare_history(snap_root: Path, task_name: str) -> dict[str, Any]:
    """Regenerate the learning history (sim.paper_corpora.history_plan) and set
    its return histogram beside the real one."""
    from oil_nodes.sim import make_task
    from oil_nodes.sim.paper_corpora import compare_histories, history_plan, real_history, run_plan

    log = json.loads((snap_root / task_name / "log.json").read_text())
    plan = history_plan(log, task_name)
    task = make_task(log["task"])
    t0 = time.monotonic()
    episodes = run_plan(task, snap_root, plan)
    task.close()
    real = real_history(log)[: len(plan)]
    out = compare_histories(real, [e.return_ for e in episodes])
    out.update({"transitions": [sum(sum(s["lengths_since_previous"]) for s in log["snapshots"][1:]),
                                sum(e.length for e in episodes)],
                "rollout_s": round(time.monotonic() - t0, 1)})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task", nargs="?", choices=sorted(LEARNERS), help="the learner (a task, or e.g. hopper_sac)")
    ap.add_argument("--until-steps", type=int, help="train until this many env steps in all (default: the budget)")
    ap.add_argument("--chunk-s", type=float, help="stop this chunk after this many seconds of wall clock")
    ap.add_argument("--snapshot-every", type=int, help="env steps between snapshots (default: the task's)")
    ap.add_argument("--hyper", action="append", default=[], metavar="KEY=JSON",
                    help="override a stable-baselines3 argument (tests, experiments; recorded in log.json)")
    ap.add_argument("--state", type=Path, default=ROOT / "out" / "learners", help="resumable state (not committed)")
    ap.add_argument("--snapshots", type=Path, default=ROOT / "learners", help="committed snapshots and logs")
    ap.add_argument("--status", action="store_true", help="print where each learner stands and exit")
    ap.add_argument("--evaluate", action="store_true",
                    help="score every committed snapshot (all tasks, or the one given) into --results")
    ap.add_argument("--compare-history", action="store_true",
                    help="regenerate the task's learning history from its snapshots and compare the returns")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "learners.json")
    args = ap.parse_args(argv)
    if args.status:
        print(json.dumps(status(args.state, args.snapshots), indent=1))
        return 0
    if args.compare_history:
        if not args.task:
            ap.error("--compare-history needs a task")
        results = json.loads(args.results.read_text()) if args.results.exists() else {}
        comparison = compare_history(args.snapshots, args.task)
        results.setdefault(args.task, {})["history_comparison"] = comparison
        args.results.parent.mkdir(parents=True, exist_ok=True)
        write_text(args.results, json.dumps(results, indent=1) + "\n")
        print(json.dumps({k: comparison[k] for k in ("episodes", "transitions", "mean", "ks_distance")}))
        return 0
    if args.evaluate:
        tasks = [args.task] if args.task else list(LEARNERS)
        results = json.loads(args.results.read_text()) if args.results.exists() else {}
        for name, scores in evaluate_learners(args.snapshots, tasks).items():
            results[name] = {**results.get(name, {}), **scores}  # keeps a history_comparison
        args.results.parent.mkdir(parents=True, exist_ok=True)
        write_text(args.results, json.dumps(results, indent=1) + "\n")
        print(json.dumps({t: {"env_steps": r["env_steps"], "expert": r["expert"]} for t, r in results.items()}))
        return 0
    if args.task is None:
        ap.error("a task is needed (or --status)")
    learner = LEARNERS[args.task]
    if args.snapshot_every:
        learner = replace(learner, snapshot_every=args.snapshot_every)
    for item in args.hyper:
        key, _, value = item.partition("=")
        if key not in learner.hyper:
            ap.error(f"--hyper {key}: not one of {', '.join(sorted(learner.hyper))}")
        learner = replace(learner, hyper={**learner.hyper, key: json.loads(value)})
    until = args.until_steps if args.until_steps is not None else learner.budget_steps
    print(json.dumps(train(learner, until, args.chunk_s, args.state, args.snapshots)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
