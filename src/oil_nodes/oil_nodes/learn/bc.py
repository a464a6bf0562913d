"""Behaviour cloning: maximum likelihood of the logged actions.

    min_pi  J_BC(pi) = -1/N sum_k log pi(a_k | s_k)        (the DWBC paper, "Behavior Cloning")

with the tanh-Gaussian policy of ``policy.py`` (learned std by default, as the
BC baseline of the COIL code: std head clamped, Adam lr 3e-4, betas
(0.9, 0.999), batch 256). Three variants, the baselines both papers compare
against and the quantity-quality dilemma of the COIL paper (Figure 1):

  * ``variant="all"``     every episode (BC-all);
  * ``variant="expert"``  only episodes labelled expert (BC-exp / BC-pos);
  * ``variant="topk"``    the top ``top_percent``% of episodes by return
    (ceil, at least one; the COIL code's ``filter_percent``).

Minibatches are drawn uniformly with replacement from the chosen transitions
with each seed's own ``torch.Generator``; several seeds train together as one
batched policy (``seeds=[...]``, see ``base``), each exactly as it would alone.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from oil_nodes.learn.base import AlgorithmBase, nll
from oil_nodes.learn.config import check, check_average, check_choice
from oil_nodes.learn.data import failed_episodes, top_fraction
from oil_nodes.learn.policy import TanhGaussianPolicy
from oil_nodes.learn.stacked import Adam, Stack
from oil_nodes.learn.vision import VisionConfig

VARIANTS = ("all", "expert", "topk")


@dataclass
class Config(VisionConfig):
    variant: str = "all"  # "all" | "expert" | "topk"
    top_percent: float = 10.0  # variant "topk": the best top_percent% of episodes by return
    steps: int = 10_000  # gradient steps (COIL code's BC: ~100k on D4RL; our corpora hold 1.5k-5k transitions)
    batch_size: int = 256
    lr: float = 3e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    hidden: tuple[int, ...] = (256, 256)
    fixed_std: float | None = None  # None: learned std (COIL code's BC baseline)
    # The decay of a moving (Polyak) average of the policy's weights, which the checkpoint then
    # holds, e.g. 0.9999; None: the last step's weights. Training is the same either way.
    policy_average: float | None = None
    # Leave out the chosen episodes that failed: ended terminated with less return than the median
    # of those that ran their time (learn.data.failed_episodes; on a locomotion task, falls).
    exclude_failed: bool = False
    log_every: int = 500  # steps between progress callbacks
    deterministic: bool = True  # torch.use_deterministic_algorithms

    def validate(self) -> None:
        check_choice("bc.variant", self.variant, VARIANTS)
        check(0.0 < self.top_percent <= 100.0, f"bc.top_percent must be in (0, 100], got {self.top_percent}")
        check(self.steps >= 0, f"bc.steps must be >= 0, got {self.steps}")
        check(self.batch_size >= 1, f"bc.batch_size must be >= 1, got {self.batch_size}")
        check(self.lr > 0, f"bc.lr must be > 0, got {self.lr}")
        check(len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden), f"bc.hidden: bad layer sizes {self.hidden}")
        check(self.log_every >= 1, f"bc.log_every must be >= 1, got {self.log_every}")
        check_average("bc.policy_average", self.policy_average)


def bc_update(policy: nn.Module, optimizer: Adam, obs_n: Tensor, act_unit: Tensor,
              members: Sequence[int] | None = None) -> Tensor:
    """One gradient step on J_BC of every member (or of ``members`` only:
    their rows of the [K, B, .] batch); returns the (detached) losses [K]."""
    loss = nll(policy, obs_n, act_unit)
    optimizer.zero_grad()
    (loss.sum() if members is None else loss[list(members)].sum()).backward()
    optimizer.step(members)
    return loss.detach()


class BC(AlgorithmBase):
    name = "bc"
    Config = Config

    def __init__(self, dataset: Any, config: Config | dict | None = None, device: str | torch.device = "cpu",
                 seed: int = 0, seeds: Sequence[int] | None = None):
        super().__init__(dataset, config, device, seed, seeds)
        c = self.config
        d = self.data
        if c.variant == "all":
            ids = d.episode_ids()
        elif c.variant == "expert":
            ids = d.episode_ids("expert")
            if len(ids) == 0:
                raise ValueError("bc (variant expert): the dataset has no episode labelled expert")
        else:
            ids = top_fraction(d.returns, d.episode_ids(), c.top_percent)
        if c.exclude_failed:
            ids = np.setdiff1d(ids, failed_episodes(d.returns, d.terminated, ids))
        self.episodes = [int(i) for i in ids]
        self.index = d.index(ids)
        self.policies = self._stack(lambda: TanhGaussianPolicy(d.obs_dim, d.act_dim, c.hidden, c.fixed_std,
                                                                  encoder=self.encoder), salt=1)
        self.optimizer = self._adam(self.policies, c.lr, c.betas, c.weight_decay)
        self.policy_average = self._average(self.policies) if c.policy_average is not None else None

    def _stacks(self) -> dict[str, Stack]:
        return {"policy": self.policies, **({"policy_average": self.policy_average} if self.policy_average is not None else {})}

    def _optimizers(self) -> dict[str, Adam]:
        return {"policy": self.optimizer}

    def run(self, callback: Callable[[dict], None] | None = None, should_stop: Callable[[], bool] = lambda: False) -> dict:
        c, st = self.config, self.state  # every seed follows the same schedule
        t0 = time.perf_counter()
        loss = None
        stage = f"bc-{c.variant}"
        indices = [self.index] * self.size
        while st["step"] < c.steps:
            if should_stop():
                break
            obs, act = self.data.sample_members(indices, c.batch_size, self.generators)
            loss = bc_update(self.policies.module, self.optimizer, obs, act)
            if self.policy_average is not None:
                self._update_average(self.policy_average, self.policies, c.policy_average)
            for s in self.states:
                s["step"] += 1
            if st["step"] % c.log_every == 0 or st["step"] == c.steps:
                self._progress(callback, stage, len(self.episodes), total_steps=c.steps, t0=t0, losses={"bc": loss})
        if loss is not None:
            self._record_losses({"bc": loss})
        for s in self.states:
            s["done"] = s["step"] >= c.steps
        self._add_elapsed(t0)
        return self._result([{**self.metrics(k), "variant": c.variant, "episodes": list(self.episodes),
                              "transitions": int(self.index.numel())} for k in range(self.size)])
