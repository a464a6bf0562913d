"""Policies, the observation normaliser, the action scaler, and the training
scaffolding every algorithm of ``oil_nodes.learn`` shares.

The policy is the one of both seeds' code: an MLP (2 x 256, ReLU) giving the
mean and log-std of a Gaussian over pre-tanh actions, squashed by tanh into
[-1, 1] (``ActionScaler`` maps the task's limits to that box). Its
log-likelihood is a log-*density* (it can be positive), per action dimension
``log N(atanh a; mu, sigma) - log(1 - a^2)``, the Jacobian in the stable form
``2 (log 2 - x - softplus(-2x))`` that torch's ``TanhTransform`` uses. Actions
are clipped to +-(1 - 1e-7) first, as the DWBC code does (an action at the
limit would otherwise have atanh = inf). The deterministic action is
``tanh(mean)`` (both codes evaluate it).

``TanhGaussianPolicy(..., fixed_std=1.0)`` is COIL's policy (a constant std,
no std head: its NLL is a squared error in atanh space); ``fixed_std=None``
learns the std (BC, DWBC).

``EnsembleTanhGaussianPolicy`` holds K such members as batched weights (one
matmul per layer for all members) and is the mixture ``1/K sum_k pi_k``:
BCND's policy.

The scaffolding (``TransitionData``, ``AlgorithmBase``) keeps the whole
dataset on the device as float32 tensors (normalised observations, actions in
[-1, 1], the episode table), draws minibatches with a ``torch.Generator``
the algorithm owns, and turns modules, optimisers and the generator into the
(tensors, JSON meta) pair of ``state_dict`` with no pickle anywhere.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, fields
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from oil_nodes.learn.gaussian import GaussianPolicy

ACTION_EPS = 1e-7  # DWBC code: actions clipped to +-(1 - EPS) before atanh
LOG_STD_BOUNDS = (-5.0, 2.0)  # DWBC code (rlkit/COIL: -20, 2)
MEAN_CLIP = 9.0  # DWBC code: the pre-tanh mean clipped to +-9
LOG2 = math.log(2.0)
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


# --------------------------------------------------------------------------
# Observation normaliser and action scaler (the checkpoint carries both).


class Normalizer:
    """``(obs - mean) / (std + eps)``; from dataset statistics (DWBC code: the
    mean/std of all states, std + 1e-3). ``Normalizer.identity(dim)`` leaves
    observations as they are (COIL code: ``scale_env_with_demo_stats: false``)."""

    def __init__(self, mean: Sequence[float], std: Sequence[float], eps: float = 1e-3):
        self.mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        self.std = np.asarray(std, dtype=np.float64).reshape(-1)
        self.eps = float(eps)
        if self.mean.shape != self.std.shape:
            raise ValueError(f"Normalizer: mean has {self.mean.size} values, std {self.std.size}")
        if not (np.all(np.isfinite(self.mean)) and np.all(np.isfinite(self.std))):
            raise ValueError("Normalizer: mean/std not finite")
        if np.any(self.std + self.eps <= 0):
            raise ValueError("Normalizer: std + eps must be > 0 in every dimension")
        self._scale = 1.0 / (self.std + self.eps)
        self._cache: dict[str, tuple[Tensor, Tensor]] = {}

    @classmethod
    def from_dataset(cls, dataset: Any, eps: float = 1e-3) -> "Normalizer":
        s = dataset.stats["observations"]
        return cls(s["mean"], s["std"], eps)

    @classmethod
    def identity(cls, dim: int) -> "Normalizer":
        return cls(np.zeros(dim), np.ones(dim), 0.0)

    @property
    def dim(self) -> int:
        return int(self.mean.size)

    def normalize(self, obs: Any) -> Any:
        """NumPy in, float64 NumPy out; a tensor in, a tensor out (its dtype/device)."""
        if isinstance(obs, Tensor):
            key = f"{obs.device}:{obs.dtype}"
            if key not in self._cache:
                self._cache[key] = (torch.as_tensor(self.mean, dtype=obs.dtype, device=obs.device),
                                    torch.as_tensor(self._scale, dtype=obs.dtype, device=obs.device))
            m, k = self._cache[key]
            return (obs - m) * k
        return (np.asarray(obs, dtype=np.float64) - self.mean) * self._scale

    __call__ = normalize

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist(), "eps": self.eps}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Normalizer":
        return cls(d["mean"], d["std"], d.get("eps", 1e-3))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Normalizer) and self.to_dict() == other.to_dict()


class ActionScaler:
    """The task's action box [low, high] <-> the policy's [-1, 1]."""

    def __init__(self, low: Sequence[float], high: Sequence[float]):
        self.low = np.asarray(low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(high, dtype=np.float64).reshape(-1)
        if self.low.shape != self.high.shape:
            raise ValueError(f"ActionScaler: low has {self.low.size} values, high {self.high.size}")
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high))):
            raise ValueError("ActionScaler: action limits must be finite (a tanh policy needs a box)")
        if np.any(self.high <= self.low):
            raise ValueError(f"ActionScaler: high must exceed low ({self.low.tolist()} .. {self.high.tolist()})")
        self._half = 0.5 * (self.high - self.low)
        self._mid = 0.5 * (self.high + self.low)

    @classmethod
    def from_spec(cls, spec: Any) -> "ActionScaler":
        return cls(spec.action.low, spec.action.high)

    @property
    def dim(self) -> int:
        return int(self.low.size)

    def to_unit(self, action: Any) -> np.ndarray:
        """Spec units -> [-1, 1] (clipped: a logged action beyond the limits is the limit)."""
        return np.clip((np.asarray(action, dtype=np.float64) - self._mid) / self._half, -1.0, 1.0)

    def from_unit(self, unit: Any) -> np.ndarray:
        """[-1, 1] -> spec units, clipped to the limits."""
        a = self._mid + np.asarray(unit, dtype=np.float64) * self._half
        return np.clip(a, self.low, self.high)

    def to_dict(self) -> dict[str, Any]:
        return {"low": self.low.tolist(), "high": self.high.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ActionScaler":
        return cls(d["low"], d["high"])

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ActionScaler) and self.to_dict() == other.to_dict()


# --------------------------------------------------------------------------
# The tanh-squashed Gaussian policy.


def gaussian_log_prob(mu: Tensor, log_std: Tensor, x: Tensor) -> Tensor:
    """Per-dimension log N(x; mu, exp(log_std)), broadcasting."""
    return -0.5 * ((x - mu) * torch.exp(-log_std)) ** 2 - log_std - HALF_LOG_2PI


def tanh_gaussian_log_prob(mu: Tensor, log_std: Tensor, act_unit: Tensor, eps: float = ACTION_EPS,
                           jacobian: bool = True) -> Tensor:
    """Per-dimension log-density of ``act_unit`` under tanh(N(mu, exp(log_std))),
    broadcasting; the action is clipped to +-(1 - eps) first. ``jacobian=False``
    gives the density of the pre-tanh action atanh(a) instead (no -log(1 - a^2)
    term: that term depends on the action only and grows without bound at the
    limits, which matters wherever densities are compared across actions)."""
    a = act_unit.clamp(-1.0 + eps, 1.0 - eps)
    x = torch.atanh(a)
    log_normal = gaussian_log_prob(mu, log_std, x)
    if not jacobian:
        return log_normal
    log_det = 2.0 * (LOG2 - x - F.softplus(-2.0 * x))  # log(1 - tanh(x)^2), stable
    return log_normal - log_det


def _rlkit_init(layers: Sequence[nn.Linear], heads: Sequence[nn.Linear]) -> None:
    """rlkit's ``fanin_init`` as COIL uses it: hidden weights U(+-1/sqrt(size[0]))
    (size[0] is out_features: the rlkit quirk), biases 0.1; heads U(+-1e-3)."""
    with torch.no_grad():
        for layer in layers:
            bound = 1.0 / math.sqrt(layer.weight.shape[0])
            layer.weight.uniform_(-bound, bound)
            layer.bias.fill_(0.1)
        for head in heads:
            head.weight.uniform_(-1e-3, 1e-3)
            head.bias.uniform_(-1e-3, 1e-3)


def _gaussian_head(net: nn.Module, h: Tensor) -> tuple[Tensor, Tensor]:
    """The hidden layers, then (mean, log_std) of the pre-tanh Gaussian; shared
    by the single policy and the ensemble (whose layers are batched)."""
    for layer in net.layers:
        h = F.relu(layer(h))
    mu = net.mu(h)
    if net.mean_clip is not None:
        mu = mu.clamp(-net.mean_clip, net.mean_clip)
    if net.log_std is None:
        return mu, torch.full_like(mu, math.log(net.fixed_std))
    return mu, net.log_std(h).clamp(*net.log_std_bounds)


class TanhGaussianPolicy(nn.Module):
    """pi(a|s) = tanh(N(mu(s), sigma(s))); obs normalised, actions in [-1, 1].

    ``fixed_std``: a constant std (COIL code: 1.0) instead of a learned head.
    ``init``: "torch" (PyTorch defaults; the released DWBC code) or "rlkit"
    (COIL code's fanin init).
    """

    kind = "tanh_gaussian"

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256), fixed_std: float | None = None,
                 *, log_std_bounds: Sequence[float] = LOG_STD_BOUNDS, mean_clip: float | None = MEAN_CLIP,
                 action_eps: float = ACTION_EPS, init: str = "torch"):
        super().__init__()
        if fixed_std is not None and not fixed_std > 0:
            raise ValueError(f"fixed_std must be > 0 or None, got {fixed_std}")
        if init not in ("torch", "rlkit"):
            raise ValueError(f"init must be 'torch' or 'rlkit', got {init!r}")
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.fixed_std = None if fixed_std is None else float(fixed_std)
        self.log_std_bounds = (float(log_std_bounds[0]), float(log_std_bounds[1]))
        self.mean_clip = None if mean_clip is None else float(mean_clip)
        self.action_eps = float(action_eps)
        self.init = init
        layers, d = [], self.obs_dim
        for h in self.hidden:
            layers.append(nn.Linear(d, h))
            d = h
        self.layers = nn.ModuleList(layers)
        self.mu = nn.Linear(d, self.act_dim)
        self.log_std = nn.Linear(d, self.act_dim) if self.fixed_std is None else None
        if init == "rlkit":
            _rlkit_init(self.layers, [m for m in (self.mu, self.log_std) if m is not None])

    def config(self) -> dict[str, Any]:
        """Constructor arguments (JSON-able); ``build_policy(config)`` rebuilds it."""
        return {"kind": self.kind, "obs_dim": self.obs_dim, "act_dim": self.act_dim, "hidden": list(self.hidden),
                "fixed_std": self.fixed_std, "log_std_bounds": list(self.log_std_bounds),
                "mean_clip": self.mean_clip, "action_eps": self.action_eps, "init": self.init}

    def forward(self, obs_n: Tensor) -> tuple[Tensor, Tensor]:
        """(mean, log_std) of the pre-tanh Gaussian, each [B, act_dim]."""
        return _gaussian_head(self, obs_n)

    def log_prob_per_dim(self, obs_n: Tensor, act_unit: Tensor) -> Tensor:
        """[B, act_dim]: the per-dimension log-density (DWBC's discriminator input)."""
        mu, log_std = self(obs_n)
        return tanh_gaussian_log_prob(mu, log_std, act_unit, self.action_eps)

    def log_prob(self, obs_n: Tensor, act_unit: Tensor) -> Tensor:
        """[B]: log pi(a|s), summed over action dimensions."""
        return self.log_prob_per_dim(obs_n, act_unit).sum(-1)

    def act(self, obs_n: Tensor) -> Tensor:
        """[B, act_dim]: the deterministic action tanh(mean)."""
        return torch.tanh(self(obs_n)[0])


class _BatchedLinear(nn.Module):
    """K independent linear layers applied as one batched matmul: [K, B, i] -> [K, B, o]."""

    def __init__(self, members: int, d_in: int, d_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, d_in, d_out))
        self.bias = nn.Parameter(torch.empty(members, 1, d_out))
        bound = 1.0 / math.sqrt(d_in)  # nn.Linear's default init, per member
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)
            self.bias.uniform_(-bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleTanhGaussianPolicy(nn.Module):
    """K tanh-Gaussian members; as a policy, the mixture pi(a|s) = 1/K sum_k pi_k(a|s).

    ``log_prob`` is the mixture's log-density; ``act`` is its (approximate)
    mode: of the K member modes tanh(mu_k(s)), the one the mixture gives the
    highest density ("mode", BCND: the mode of the noisy demonstrators is the
    expert) or the mean of the member modes ("mean").
    """

    kind = "tanh_gaussian_ensemble"

    def __init__(self, obs_dim: int, act_dim: int, members: int = 5, hidden: Sequence[int] = (256, 256),
                 fixed_std: float | None = None, *, log_std_bounds: Sequence[float] = LOG_STD_BOUNDS,
                 mean_clip: float | None = MEAN_CLIP, action_eps: float = ACTION_EPS, act_mode: str = "mode"):
        super().__init__()
        if members < 1:
            raise ValueError(f"members must be >= 1, got {members}")
        if act_mode not in ("mode", "mean"):
            raise ValueError(f"act_mode must be 'mode' or 'mean', got {act_mode!r}")
        if fixed_std is not None and not fixed_std > 0:
            raise ValueError(f"fixed_std must be > 0 or None, got {fixed_std}")
        self.obs_dim, self.act_dim, self.members = int(obs_dim), int(act_dim), int(members)
        self.hidden = tuple(int(h) for h in hidden)
        self.fixed_std = None if fixed_std is None else float(fixed_std)
        self.log_std_bounds = (float(log_std_bounds[0]), float(log_std_bounds[1]))
        self.mean_clip = None if mean_clip is None else float(mean_clip)
        self.action_eps = float(action_eps)
        self.act_mode = act_mode
        layers, d = [], self.obs_dim
        for h in self.hidden:
            layers.append(_BatchedLinear(self.members, d, h))
            d = h
        self.layers = nn.ModuleList(layers)
        self.mu = _BatchedLinear(self.members, d, self.act_dim)
        self.log_std = _BatchedLinear(self.members, d, self.act_dim) if self.fixed_std is None else None

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, "obs_dim": self.obs_dim, "act_dim": self.act_dim, "members": self.members,
                "hidden": list(self.hidden), "fixed_std": self.fixed_std, "log_std_bounds": list(self.log_std_bounds),
                "mean_clip": self.mean_clip, "action_eps": self.action_eps, "act_mode": self.act_mode}

    def forward(self, obs_n: Tensor) -> tuple[Tensor, Tensor]:
        """obs [B, obs_dim] (shared by the members) or [K, B, obs_dim] -> (mu, log_std), each [K, B, act_dim]."""
        return _gaussian_head(self, obs_n if obs_n.dim() == 3 else obs_n.unsqueeze(0).expand(self.members, -1, -1))

    def member_log_prob(self, obs_n: Tensor, act_unit: Tensor, jacobian: bool = True) -> Tensor:
        """[K, B]: log pi_k(a|s) of every member (obs/act [B, .] shared, or [K, B, .] per member)."""
        mu, log_std = self(obs_n)
        a = act_unit if act_unit.dim() == 3 else act_unit.unsqueeze(0)
        return tanh_gaussian_log_prob(mu, log_std, a, self.action_eps, jacobian).sum(-1)

    def log_prob(self, obs_n: Tensor, act_unit: Tensor, jacobian: bool = True) -> Tensor:
        """[B]: log of the mixture density 1/K sum_k pi_k(a|s) (``jacobian=False``:
        the mixture's density of the pre-tanh action)."""
        return torch.logsumexp(self.member_log_prob(obs_n, act_unit, jacobian), 0) - math.log(self.members)

    def log_prob_per_dim(self, obs_n: Tensor, act_unit: Tensor) -> Tensor:
        """[B, act_dim]: per-dimension log-densities of the mixture's marginals
        (what a DWBC discriminator takes; their sum is not the joint mixture density)."""
        mu, log_std = self(obs_n)
        lp = tanh_gaussian_log_prob(mu, log_std, act_unit.unsqueeze(0), self.action_eps)  # [K, B, A]
        return torch.logsumexp(lp, 0) - math.log(self.members)

    def act(self, obs_n: Tensor) -> Tensor:
        mu, log_std = self(obs_n)  # [K, B, A]
        modes = torch.tanh(mu)
        if self.act_mode == "mean" or self.members == 1:
            return modes.mean(0)
        # The mixture's density at each member's pre-tanh mode: lp[j, k, b] = log N(mu_j(b); mu_k(b), sigma_k(b))
        # (in pre-tanh space: the tanh Jacobian would favour modes near the limits whatever the members say).
        lp = gaussian_log_prob(mu.unsqueeze(0), log_std.unsqueeze(0), mu.unsqueeze(1)).sum(-1)
        score = torch.logsumexp(lp, 1)  # [K(j), B]
        best = score.argmax(0)  # [B]
        return modes.gather(0, best.view(1, -1, 1).expand(1, -1, self.act_dim)).squeeze(0)


POLICY_KINDS = {TanhGaussianPolicy.kind: TanhGaussianPolicy, EnsembleTanhGaussianPolicy.kind: EnsembleTanhGaussianPolicy}
POLICY_KINDS[GaussianPolicy.kind] = GaussianPolicy  # PPO actors of the online learners (learn/gaussian.py)


def build_policy(config: dict[str, Any]) -> nn.Module:
    """A policy from ``policy.config()`` (what a checkpoint stores beside the weights)."""
    c = dict(config)
    kind = c.pop("kind", TanhGaussianPolicy.kind)
    if kind not in POLICY_KINDS:
        raise ValueError(f"unknown policy kind {kind!r}; known: {', '.join(POLICY_KINDS)}")
    obs_dim, act_dim = c.pop("obs_dim"), c.pop("act_dim")
    return POLICY_KINDS[kind](obs_dim, act_dim, **c)


def make_act_fn(policy: nn.Module, normalizer: Normalizer, scaler: ActionScaler,
                device: str | torch.device = "cpu") -> Callable[[np.ndarray], np.ndarray]:
    """obs (the spec's observation vector, NumPy) -> the deterministic action in
    the spec's units and limits (what ``oil_nodes.sim.evaluate`` takes)."""
    device = torch.device(device)

    def act(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(normalizer.normalize(np.asarray(obs, dtype=np.float64).reshape(1, -1)),
                            dtype=torch.float32, device=device)
        with torch.no_grad():
            u = policy.act(x)[0].double().cpu().numpy()
        return scaler.from_unit(u)

    return act


# --------------------------------------------------------------------------
# Configuration base.


@dataclass
class ConfigBase:
    """Typed hyperparameters, validated once (``validate``) at construction."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):  # JSON/YAML give lists; keep tuples for hashing and equality
                setattr(self, f.name, tuple(v))
        self.validate()

    def validate(self) -> None:  # overridden
        pass

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "ConfigBase":
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{cls.__module__}.{cls.__qualname__}: unknown option(s) {unknown}; "
                             f"known: {sorted(known)}")
        return cls(**d)


def check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def check_choice(name: str, value: Any, choices: Iterable[Any]) -> None:
    choices = tuple(choices)
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")


# --------------------------------------------------------------------------
# The dataset on the device.


class TransitionData:
    """Every transition of a dataset on ``device``: ``obs`` [N, obs_dim]
    normalised, ``act`` [N, act_dim] in [-1, 1] (float32), plus the episode
    table as NumPy (start, length, return, label)."""

    def __init__(self, dataset: Any, normalizer: Normalizer, scaler: ActionScaler, device: torch.device):
        obs = np.asarray(dataset.observations, dtype=np.float64)
        act = np.asarray(dataset.actions, dtype=np.float64)
        if obs.ndim != 2 or act.ndim != 2 or len(obs) != len(act):
            raise ValueError(f"dataset: observations {obs.shape} and actions {act.shape} do not pair up")
        if obs.shape[1] != normalizer.dim or act.shape[1] != scaler.dim:
            raise ValueError(f"dataset: obs_dim {obs.shape[1]} / act_dim {act.shape[1]}, the normaliser and "
                             f"action limits have {normalizer.dim} / {scaler.dim}")
        if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(act))):
            raise ValueError("dataset: observations or actions are not finite")
        self.device = device
        self.obs = torch.as_tensor(normalizer.normalize(obs), dtype=torch.float32, device=device)
        self.act = torch.as_tensor(scaler.to_unit(act), dtype=torch.float32, device=device)
        eps = list(dataset.episodes)
        self.starts = np.array([e.start for e in eps], dtype=np.int64)
        self.lengths = np.array([e.length for e in eps], dtype=np.int64)
        self.returns = np.array([e.episode_return for e in eps], dtype=np.float64)
        self.labels = [e.label for e in eps]
        self.num_episodes = len(eps)
        if np.any(self.starts + self.lengths > len(obs)) or np.any(self.starts < 0):
            raise ValueError("dataset: the episode table runs outside the arrays")

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.act.shape[1])

    def episode_ids(self, label: str | None = None) -> np.ndarray:
        """Episodes with at least one transition (and ``label``, if given)."""
        keep = [i for i in range(self.num_episodes) if self.lengths[i] > 0 and (label is None or self.labels[i] == label)]
        return np.array(keep, dtype=np.int64)

    def segments(self, episode_ids: Sequence[int]) -> tuple[Tensor, Tensor, Tensor]:
        """For episodes ``episode_ids`` (in that order): (transition index [M],
        segment id [M] in 0..P-1, lengths [P]) on the device, built without a
        Python loop over steps."""
        ids = torch.as_tensor(np.asarray(episode_ids, dtype=np.int64), device=self.device)
        starts = torch.as_tensor(self.starts, device=self.device)[ids]
        lengths = torch.as_tensor(self.lengths, device=self.device)[ids]
        seg = torch.repeat_interleave(torch.arange(len(ids), device=self.device), lengths)
        offsets = torch.cumsum(lengths, 0) - lengths
        pos = torch.arange(seg.numel(), device=self.device) - offsets[seg]
        return starts[seg] + pos, seg, lengths

    def index(self, episode_ids: Sequence[int]) -> Tensor:
        """Transition indices [M] of the episodes ``episode_ids``."""
        return self.segments(episode_ids)[0]

    def sample(self, index: Tensor, batch_size: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """A minibatch drawn uniformly with replacement from the transitions ``index``."""
        pick = index[torch.randint(index.numel(), (batch_size,), generator=generator, device=self.device)]
        return self.obs[pick], self.act[pick]


def top_fraction(returns: np.ndarray, ids: np.ndarray, percent: float) -> np.ndarray:
    """The ceil(percent% of |ids|) episodes of ``ids`` with the highest returns
    (at least one; ties broken by episode order)."""
    n = max(1, int(math.ceil(len(ids) * float(percent) / 100.0 - 1e-9)))
    order = np.argsort(-returns[ids], kind="stable")
    return np.sort(ids[order[:n]])


# --------------------------------------------------------------------------
# Algorithm scaffolding: device, seeding, state_dict without pickle, progress.


def seeded_init(seed: int, build: Callable[[], nn.Module]) -> nn.Module:
    """Build a module with CPU RNG seeded by ``seed``, leaving the global RNG as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        return build()


def set_deterministic(device: torch.device) -> None:
    """Ask torch for deterministic kernels (cheap for these MLPs); on CUDA,
    cuBLAS needs a fixed workspace for that."""
    if device.type == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=True)


def _jsonable(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, Tensor):
        return v.item()
    return v


def optimizer_state(opt: torch.optim.Optimizer, prefix: str) -> tuple[dict[str, Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors, keys = {}, {}
    for idx, st in sd["state"].items():
        keys[str(idx)] = {}
        for k, v in st.items():
            if isinstance(v, Tensor):
                tensors[f"{prefix}.{idx}.{k}"] = v.detach().to("cpu", copy=True)
                keys[str(idx)][k] = "tensor"
            else:
                keys[str(idx)][k] = _jsonable(v)
    groups = [_jsonable(g) for g in sd["param_groups"]]
    return tensors, {"param_groups": groups, "state": keys}


def load_optimizer_state(opt: torch.optim.Optimizer, prefix: str, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
    state = {}
    for idx, keys in meta["state"].items():
        st = {}
        for k, v in keys.items():
            st[k] = tensors[f"{prefix}.{idx}.{k}"].clone() if v == "tensor" else v
        state[int(idx)] = st
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    opt.load_state_dict({"state": state, "param_groups": groups})


class AlgorithmBase:
    """What the algorithms share. A subclass sets ``name``, ``Config``, builds
    its modules/optimisers in ``__init__`` (after ``super().__init__``) and
    lists them in ``_modules``/``_optimizers``; its loop state lives in
    ``self.state`` (a JSON-able dict). ``state_dict``/``load_state_dict`` then
    cover everything needed to continue bit for bit."""

    name = "base"
    Config: type = ConfigBase

    def __init__(self, dataset: Any, config: Any = None, device: str | torch.device = "cpu", seed: int = 0):
        if config is None:
            config = self.Config()
        elif isinstance(config, dict):
            config = self.Config.from_dict(config)
        if not isinstance(config, self.Config):
            raise TypeError(f"{self.name}: config must be a {self.Config.__qualname__} or a dict, got {type(config).__name__}")
        self.config = config
        self.device = torch.device(device)
        self.seed = int(seed)
        if getattr(config, "deterministic", True):
            set_deterministic(self.device)
        self.dataset_id = getattr(dataset, "id", "")
        self.normalizer = self._make_normalizer(dataset)
        self.scaler = ActionScaler.from_spec(dataset.spec)
        self.data = TransitionData(dataset, self.normalizer, self.scaler, self.device)
        if self.data.num_episodes == 0 or len(self.data) == 0:
            raise ValueError(f"{self.name}: the dataset has no transitions")
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(self.seed)
        self.state: dict[str, Any] = {"step": 0, "elapsed_s": 0.0, "done": False}
        self.last_losses: dict[str, float] = {}

    # -- hooks ---------------------------------------------------------------
    def _make_normalizer(self, dataset: Any) -> Normalizer:
        return Normalizer.from_dataset(dataset)

    def _modules(self) -> dict[str, nn.Module]:
        return {"policy": self.policy}

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {}

    def _extra_tensors(self) -> dict[str, Tensor]:
        return {}

    def _load_extra_tensors(self, tensors: dict[str, Tensor]) -> None:
        pass

    # -- helpers -------------------------------------------------------------
    def _init(self, build: Callable[[], nn.Module], salt: int) -> nn.Module:
        """A module initialised from (seed, salt), independent of the global RNG."""
        return seeded_init(self.seed * 1000 + salt, build).to(self.device)

    def _progress(self, callback: Callable[[dict], None] | None, stage: str, pool_size: int = 0,
                  return_filter: float = float("nan"), total_steps: int = 0, t0: float | None = None,
                  losses: dict[str, Tensor] | None = None, **extra: Any) -> None:
        if losses:
            self.last_losses = {k: float(v) for k, v in losses.items()}
        if callback is None:
            return
        elapsed = self.state["elapsed_s"] + (time.perf_counter() - t0 if t0 is not None else 0.0)
        callback({"step": int(self.state["step"]), "total_steps": int(total_steps), "stage": stage,
                  "pool_size": int(pool_size), "return_filter": float(return_filter),
                  "losses": dict(self.last_losses), "elapsed_s": float(elapsed), **extra})

    # -- state ---------------------------------------------------------------
    def state_dict(self) -> tuple[dict[str, Tensor], dict[str, Any]]:
        tensors: dict[str, Tensor] = {}
        for mname, module in self._modules().items():
            for k, v in module.state_dict().items():
                tensors[f"{mname}.{k}"] = v.detach().to("cpu", copy=True)
        optim_meta = {}
        for oname, opt in self._optimizers().items():
            t, m = optimizer_state(opt, f"optim.{oname}")
            tensors.update(t)
            optim_meta[oname] = m
        tensors["rng.torch"] = self.generator.get_state().to("cpu", copy=True)
        for k, v in self._extra_tensors().items():
            tensors[f"extra.{k}"] = v.detach().to("cpu", copy=True)
        meta = {
            "algorithm": self.name,
            "config": self.config.to_dict(),
            "seed": self.seed,
            "device_type": self.device.type,
            "dataset_id": self.dataset_id,
            "policy": self.policy.config(),
            "normalizer": self.normalizer.to_dict(),
            "action_scaler": self.scaler.to_dict(),
            "optimizers": optim_meta,
            "state": _jsonable(self.state),
            "torch_version": torch.__version__,
        }
        return tensors, meta

    def load_state_dict(self, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
        if meta.get("algorithm") != self.name:
            raise ValueError(f"{self.name}: the state is of algorithm {meta.get('algorithm')!r}")
        if meta.get("dataset_id", "") != self.dataset_id:
            raise ValueError(f"{self.name}: the state was trained on dataset {meta.get('dataset_id')!r}, "
                             f"this run has dataset {self.dataset_id!r}")
        mine, theirs = self.config.to_dict(), dict(meta.get("config", {}))
        diff = sorted(k for k in set(mine) | set(theirs) if k != "log_every" and mine.get(k) != theirs.get(k))
        if diff:
            raise ValueError(f"{self.name}: the state was made with another configuration "
                             f"({', '.join(f'{k}: {theirs.get(k)!r} vs {mine.get(k)!r}' for k in diff)})")
        if int(meta.get("seed", self.seed)) != self.seed:
            raise ValueError(f"{self.name}: the state was made with seed {meta.get('seed')}, this run has {self.seed}")
        for mname, module in self._modules().items():
            prefix = f"{mname}."
            sd = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
            module.load_state_dict(sd, strict=True)
        for oname, opt in self._optimizers().items():
            load_optimizer_state(opt, f"optim.{oname}", tensors, meta["optimizers"][oname])
        rng = tensors["rng.torch"]
        if meta.get("device_type") == self.device.type:
            self.generator.set_state(rng.to(torch.uint8).cpu())
        else:  # another device's RNG stream: continue validly, but not bit for bit
            self.generator.manual_seed(self.seed + int(meta["state"]["step"]) + 1)
        self._load_extra_tensors({k[len("extra."):]: v.to(self.device) for k, v in tensors.items() if k.startswith("extra.")})
        self.state = dict(meta["state"])

    # -- common ----------------------------------------------------------------
    def metrics(self) -> dict[str, Any]:
        return {"algorithm": self.name, "steps": int(self.state["step"]), "elapsed_s": float(self.state["elapsed_s"]),
                "finished": bool(self.state["done"]), "losses": dict(self.last_losses)}


def adam(params: Iterable[Tensor], lr: float, betas: Sequence[float] = (0.9, 0.999), weight_decay: float = 0.0) -> torch.optim.Adam:
    """torch's Adam (L2 weight decay added to the gradient, as torch.optim.Adam does)."""
    return torch.optim.Adam(params, lr=lr, betas=(float(betas[0]), float(betas[1])), weight_decay=weight_decay)


def nll(policy: nn.Module, obs_n: Tensor, act_unit: Tensor) -> Tensor:
    """The BC loss: -E[log pi(a|s)]."""
    return -policy.log_prob(obs_n, act_unit).mean()
