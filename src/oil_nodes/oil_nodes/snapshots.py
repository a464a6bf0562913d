"""Online-learner snapshots as oil policies and checkpoints.

``benchmarks/learners.py`` trains one stable-baselines3 PPO per locomotion
task and commits its actor at regular steps to ``learners/<task>/`` as
``snapshot_NNNN.safetensors`` (format ``oil-learner-snapshot/1``: the actor's
weights in float16, the observation normaliser's running mean and variance in
float64, JSON metadata; no pickle). This module turns one into what the rest
of oil uses:

* ``load_snapshot(path)`` -> ``Snapshot``: the policy, a
  ``learn.gaussian.GaussianPolicy`` for a PPO learner or a
  ``learn.policy.TanhGaussianPolicy`` for a SAC one (SAC's actor is that
  policy: a log-std head clamped to [-20, 2], tanh-squashed, no mean clip),
  holding the float16-rounded weights (in float32, the rounding kept: every
  rollout uses exactly the committed numbers), the ``Normalizer``
  (std = sqrt(var + epsilon), eps 0, as ``VecNormalize`` divides), the
  ``ActionScaler`` (identity for a learner that did not normalise), and the task spec (``config/<task>.yaml``, whose
  observation is gymnasium's, so the learner's observation order holds);
* ``Snapshot.save_checkpoint(path)``: an ordinary oil checkpoint (algorithm
  ``ppo``), which ``policy_server`` serves and ``Checkpoint.load`` reads.

The learner's own box is gymnasium's action space; all four locomotion tasks
have [-1, 1] on every actuator, which is the policy's unit box, so the action
scaler is the identity. A snapshot whose box is not the spec's is refused.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.numpy import load_file

from oil_nodes.learn import ActionScaler, Normalizer, TanhGaussianPolicy
from oil_nodes.learn.gaussian import GaussianPolicy
from oil_nodes.spec import TaskSpec

# stable-baselines3's SAC actor clamps its log-std head to these (LOG_STD_MIN, LOG_STD_MAX);
# its snapshots' actors are rebuilt with the same bounds.
SAC_LOG_STD_BOUNDS = (-20.0, 2.0)

FORMAT = "oil-learner-snapshot/1"


class SnapshotError(ValueError):
    """Not a learner snapshot, or one that does not fit its task; names the file."""


@dataclass
class Snapshot:
    path: Path
    task: str
    index: int
    env_steps: int
    meta: dict[str, Any]
    policy: GaussianPolicy | TanhGaussianPolicy
    normalizer: Normalizer
    scaler: ActionScaler
    spec: TaskSpec

    def act_fn(self, stochastic: bool = False, seed: int = 0) -> SnapshotActor:
        """obs (spec vector) -> action in the spec's units: the deterministic
        clip(mean) or, with ``stochastic``, the learner's sampled action. It
        has ``reset(episode_seed)`` (``sim.evaluate`` calls it), which reseeds
        the noise from (``seed``, episode seed): an episode's actions depend on
        its seed only."""
        return SnapshotActor(self, stochastic, seed)

    def save_checkpoint(self, path: str | Path, policy_id: str | None = None) -> Path:
        """Write this snapshot as an oil checkpoint (``checkpoint.save_checkpoint``)."""
        from oil_nodes.checkpoint import save_checkpoint

        config = SimpleNamespace(
            library="stable-baselines3", algo=self.meta.get("algo", "ppo"), env_id=self.meta.get("env_id"),
            env_kwargs=json.loads(self.meta.get("env_kwargs", "{}")), snapshot=self.path.name,
            snapshot_index=self.index, env_steps=self.env_steps,
        )
        algorithm = SimpleNamespace(policy=self.policy, name="ppo", seed=int(self.meta.get("seed", 0)),
                                    config=config, normalizer=self.normalizer, scaler=self.scaler)
        dataset = SimpleNamespace(spec=self.spec, id=f"{self.task}-learner", sha256="", path="")
        return save_checkpoint(
            path, algorithm, dataset, metrics={"env_steps": self.env_steps, "snapshot_index": self.index},
            policy_id=policy_id or f"{self.task}-ppo-snapshot{self.index:04d}-step{self.env_steps}",
        )


class SnapshotActor:
    """A snapshot's policy acting on spec observations (see ``Snapshot.act_fn``)."""

    def __init__(self, snapshot: Snapshot, stochastic: bool, seed: int):
        self.snapshot, self.stochastic, self.seed = snapshot, bool(stochastic), int(seed)
        self.generator = torch.Generator()
        self.reset(0)

    def reset(self, episode_seed: int) -> None:
        state = np.random.SeedSequence([self.seed, int(episode_seed)]).generate_state(2, dtype=np.uint32)
        self.generator.manual_seed(int(state[0]) << 32 | int(state[1]))

    def act(self, obs: np.ndarray) -> np.ndarray:
        snap = self.snapshot
        x = torch.as_tensor(snap.normalizer.normalize(np.asarray(obs, dtype=np.float64).reshape(1, -1)),
                            dtype=torch.float32)
        with torch.no_grad():
            if not self.stochastic:
                u = snap.policy.act(x)
            elif isinstance(snap.policy, GaussianPolicy):
                u = snap.policy.sample(x, self.generator)
            else:  # SAC: tanh of a Gaussian sample
                mu, log_std = snap.policy(x)
                u = torch.tanh(mu + torch.exp(log_std) * torch.randn(mu.shape, generator=self.generator))
        return snap.scaler.from_unit(u[0].double().numpy())

    __call__ = act


def load_snapshot(path: str | Path, spec: TaskSpec | None = None) -> Snapshot:
    """Read ``path`` (see the module docstring); ``spec`` defaults to the task's YAML."""
    path = Path(path)
    where = f"snapshot {path}"
    try:
        with safe_open(str(path), framework="np") as f:
            meta = dict(f.metadata() or {})
        arrays = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise SnapshotError(f"{where}: not a safetensors file ({exc})") from None
    if meta.get("format") != FORMAT:
        raise SnapshotError(f"{where}: format {meta.get('format')!r}, expected {FORMAT!r}")
    try:
        task = meta["task"]
        hidden = []
        while f"pi.{len(hidden)}.weight" in arrays:
            hidden.append(int(arrays[f"pi.{len(hidden)}.weight"].shape[0]))
        obs_dim = int(arrays["obs_mean"].shape[0])
        act_dim = int(arrays["mean.bias"].shape[0])
        algo = meta.get("algo", "ppo")
        obs_clip = None if meta["obs_clip"] == "none" else float(meta["obs_clip"])
        activation = meta.get("activation", "relu")
        eps = float(meta["obs_epsilon"])
        low, high = json.loads(meta["action_low"]), json.loads(meta["action_high"])
    except (KeyError, ValueError) as exc:
        raise SnapshotError(f"{where}: bad metadata or tensors: {exc}") from None
    if spec is None:
        from oil_nodes.sim.tasks import config_path

        spec = TaskSpec.load(config_path(task))
    if spec.obs_dim != obs_dim or spec.action_dim != act_dim:
        raise SnapshotError(f"{where}: observation/action sizes {obs_dim}/{act_dim} do not match the "
                            f"{spec.task} spec's {spec.obs_dim}/{spec.action_dim}")
    if list(spec.action.low) != low or list(spec.action.high) != high:
        raise SnapshotError(f"{where}: the learner's action box {low}..{high} is not the spec's "
                            f"{list(spec.action.low)}..{list(spec.action.high)}")
    if any(lo != -1.0 or hi != 1.0 for lo, hi in zip(low, high)):
        raise SnapshotError(f"{where}: action box {low}..{high}: only [-1, 1] boxes map one to one")
    try:
        if algo == "sac":
            if activation != "relu" or obs_clip is not None:
                raise ValueError(f"a SAC actor is relu on raw observations (got {activation}, obs_clip {obs_clip})")
            policy = TanhGaussianPolicy(obs_dim, act_dim, hidden, fixed_std=None, log_std_bounds=SAC_LOG_STD_BOUNDS,
                                        mean_clip=None)
        elif algo == "ppo":
            policy = GaussianPolicy(obs_dim, act_dim, hidden, obs_clip=obs_clip, activation=activation)
        else:
            raise ValueError(f"unknown algo {algo!r}")
    except ValueError as exc:
        raise SnapshotError(f"{where}: {exc}") from None
    state = {"mu.weight": arrays["mean.weight"], "mu.bias": arrays["mean.bias"]}
    if algo == "sac":
        state.update({"log_std.weight": arrays["log_std.weight"], "log_std.bias": arrays["log_std.bias"]})
    else:
        state["log_std"] = arrays["log_std"]
    for i in range(len(hidden)):
        state[f"layers.{i}.weight"] = arrays[f"pi.{i}.weight"]
        state[f"layers.{i}.bias"] = arrays[f"pi.{i}.bias"]
    try:
        policy.load_state_dict({k: torch.from_numpy(v.astype(np.float32)) for k, v in state.items()})
    except RuntimeError as exc:
        raise SnapshotError(f"{where}: weights do not fit the architecture: {exc}") from None
    policy.eval()
    normalizer = Normalizer(arrays["obs_mean"], np.sqrt(arrays["obs_var"] + eps), eps=0.0)
    return Snapshot(path=path, task=task, index=int(meta.get("index", -1)), env_steps=int(meta.get("env_steps", -1)),
                    meta=meta, policy=policy, normalizer=normalizer, scaler=ActionScaler(low, high), spec=spec)
