"""A plain Gaussian policy with a state-independent log-std: the actor of
stable-baselines3's PPO, as the online learners (``benchmarks/learners.py``)
train it and their snapshots store it.

    mean = W_out f(... f(W_0 clip(obs_n, -c, c)))      f: relu or tanh; log_std: one parameter per action
    a ~ N(mean, exp(log_std)), clipped to the action box [-1, 1]

``obs_n`` is the observation normalised by the checkpoint's ``Normalizer``
(the learner's running mean and variance: std = sqrt(var + 1e-8), eps 0);
``obs_clip`` then clips it, as stable-baselines3's ``VecNormalize`` does
(+-10). There is no tanh: PPO samples from the Gaussian and the environment
clips, so the deterministic action is ``clip(mean, -1, 1)`` (what
stable-baselines3's ``predict(deterministic=True)`` returns).

``log_prob`` is the log-density of the *unclipped* Gaussian at the action
(the density PPO itself computes; an action logged at a limit gets the
density at the limit, not the probability mass beyond it).

It has the interface of ``policy.TanhGaussianPolicy`` that serving and
ranking use (``config``, ``forward``, ``log_prob``, ``log_prob_per_dim``,
``act``), plus ``sample`` for rolling out the learner's stochastic actions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
ACTIVATIONS = {"relu": F.relu, "tanh": torch.tanh}


class GaussianPolicy(nn.Module):
    """pi(a|s) = N(mean(s), exp(log_std)); obs normalised, actions in [-1, 1]."""

    kind = "gaussian"

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256),
                 obs_clip: float | None = 10.0, activation: str = "relu", log_std_init: float = 0.0):
        super().__init__()
        if obs_clip is not None and not obs_clip > 0:
            raise ValueError(f"obs_clip must be > 0 or None, got {obs_clip}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {activation!r}")
        self.activation = activation
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.obs_clip = None if obs_clip is None else float(obs_clip)
        layers, d = [], self.obs_dim
        for h in self.hidden:
            layers.append(nn.Linear(d, h))
            d = h
        self.layers = nn.ModuleList(layers)
        self.mu = nn.Linear(d, self.act_dim)
        self.log_std = nn.Parameter(torch.full((self.act_dim,), float(log_std_init)))

    def config(self) -> dict[str, Any]:
        """Constructor arguments (JSON-able); ``build_policy(config)`` rebuilds it."""
        return {"kind": self.kind, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "hidden": list(self.hidden), "obs_clip": self.obs_clip, "activation": self.activation}

    def forward(self, obs_n: Tensor) -> tuple[Tensor, Tensor]:
        """(mean, log_std), each [..., act_dim]."""
        h = obs_n if self.obs_clip is None else obs_n.clamp(-self.obs_clip, self.obs_clip)
        f = ACTIVATIONS[self.activation]
        for layer in self.layers:
            h = f(layer(h))
        mu = self.mu(h)
        return mu, self.log_std.expand_as(mu)

    def log_prob_per_dim(self, obs_n: Tensor, act_unit: Tensor) -> Tensor:
        """[..., act_dim]: per-dimension log N(a; mean, std)."""
        mu, log_std = self(obs_n)
        return -0.5 * ((act_unit - mu) * torch.exp(-log_std)) ** 2 - log_std - HALF_LOG_2PI

    def log_prob(self, obs_n: Tensor, act_unit: Tensor) -> Tensor:
        """[...]: log pi(a|s), summed over action dimensions."""
        return self.log_prob_per_dim(obs_n, act_unit).sum(-1)

    def act(self, obs_n: Tensor) -> Tensor:
        """The deterministic action clip(mean, -1, 1)."""
        return self(obs_n)[0].clamp(-1.0, 1.0)

    def sample(self, obs_n: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """A stochastic action, as the learner acted: mean + std * N(0, 1), clipped to [-1, 1]."""
        mu, log_std = self(obs_n)
        noise = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        return (mu + torch.exp(log_std) * noise).clamp(-1.0, 1.0)
