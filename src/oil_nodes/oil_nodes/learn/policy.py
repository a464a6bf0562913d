"""The policies: the tanh-squashed Gaussian of both papers' code, its
ensemble (BCND), ``build_policy`` (a policy from the architecture a
checkpoint stores) and ``make_act_fn`` (observation in, action out).

The policy is an MLP (2 x 256, ReLU) giving the mean and log-std of a
Gaussian over pre-tanh actions, squashed by tanh into [-1, 1]
(``preprocessing.ActionScaler`` maps the task's limits to that box). Its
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
BCND's policy. Every module here takes inputs with a leading member
dimension as well (``[K, B, .]``) once ``stacked.Stack`` has batched it over
seeds: nothing below depends on the rank of its inputs.

With cameras, ``encoder`` (a ``vision.ConvEncoder`` config) puts a
convolutional encoder per camera before the MLP: ``obs_dim`` is then the flat
observation's (vector + pixels, see ``vision``), and the MLP takes the
vector and the cameras' features. An ensemble's members each have their own.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from oil_nodes.learn.gaussian import GaussianPolicy
from oil_nodes.learn.preprocessing import ActionScaler, Normalizer
from oil_nodes.learn.vision import ConvEncoder, flat_observation

ACTION_EPS = 1e-7  # DWBC code: actions clipped to +-(1 - EPS) before atanh
LOG_STD_BOUNDS = (-5.0, 2.0)  # DWBC code (rlkit/COIL: -20, 2)
MEAN_CLIP = 9.0  # DWBC code: the pre-tanh mean clipped to +-9
LOG2 = math.log(2.0)
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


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
    if net.encoder is not None:
        h = net.encoder(h)
    for layer in net.layers:
        h = F.relu(layer(h), inplace=True)  # in place: a linear layer's backward does not need its output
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
                 action_eps: float = ACTION_EPS, init: str = "torch", encoder: dict[str, Any] | None = None):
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
        self.encoder = ConvEncoder(encoder) if encoder else None
        layers, d = [], self.encoder.out_dim if self.encoder else self.obs_dim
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
        out = {"kind": self.kind, "obs_dim": self.obs_dim, "act_dim": self.act_dim, "hidden": list(self.hidden),
               "fixed_std": self.fixed_std, "log_std_bounds": list(self.log_std_bounds),
               "mean_clip": self.mean_clip, "action_eps": self.action_eps, "init": self.init}
        return {**out, "encoder": self.encoder.config} if self.encoder else out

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
                 mean_clip: float | None = MEAN_CLIP, action_eps: float = ACTION_EPS, act_mode: str = "mode",
                 encoder: dict[str, Any] | None = None):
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
        self.encoder = ConvEncoder(encoder, members=self.members) if encoder else None
        layers, d = [], self.encoder.out_dim if self.encoder else self.obs_dim
        for h in self.hidden:
            layers.append(_BatchedLinear(self.members, d, h))
            d = h
        self.layers = nn.ModuleList(layers)
        self.mu = _BatchedLinear(self.members, d, self.act_dim)
        self.log_std = _BatchedLinear(self.members, d, self.act_dim) if self.fixed_std is None else None

    def config(self) -> dict[str, Any]:
        out = {"kind": self.kind, "obs_dim": self.obs_dim, "act_dim": self.act_dim, "members": self.members,
               "hidden": list(self.hidden), "fixed_std": self.fixed_std, "log_std_bounds": list(self.log_std_bounds),
               "mean_clip": self.mean_clip, "action_eps": self.action_eps, "act_mode": self.act_mode}
        return {**out, "encoder": self.encoder.config} if self.encoder else out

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
                device: str | torch.device = "cpu") -> Callable[..., np.ndarray]:
    """obs (the spec's observation vector, NumPy), and with cameras ``frames``
    ({name: frame}), -> the deterministic action in the spec's units and limits
    (what ``oil_nodes.sim.evaluate`` takes)."""
    device = torch.device(device)
    encoder = getattr(policy, "encoder", None)

    def act(obs: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        x = torch.as_tensor(normalizer.normalize(obs.reshape(1, -1)),
                            dtype=torch.float32, device=device)
        if encoder is not None:
            x = flat_observation(x, frames or {}, encoder.config)
        with torch.no_grad():
            u = policy.act(x)[0].double().cpu().numpy()
        return scaler.from_unit(u, obs)

    return act
