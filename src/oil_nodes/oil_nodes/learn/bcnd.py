"""BCND: Behavioral Cloning from Noisy Demonstrations (Sasaki & Yamashina,
ICLR 2021), as the imitation-learning review describes it.

Idea: if the demonstrations' sub-optimality is bounded, their *mode* is the
expert; an ensemble estimates it, and BC reweighted by the ensemble's own
likelihood of each logged action concentrates on that mode. Algorithm 1 of
the review:

    R(s, a) = 1 for all (s, a) in D;  split D into K disjoint sets D^1..D^K
    for iteration = 1 .. M:
        for k = 1 .. K:
            initialise theta^k
            for l = 1 .. L:   minibatch of N pairs from D^k;
                              ascend 1/N sum_n grad log pi_theta^k(a_n|s_n) . R(s_n, a_n)
        pi_old <- pi_theta = 1/K sum_k pi_theta^k        (the ensemble)
        R(s, a) = pi_old(a | s) for all (s, a) in D
    return pi_theta

(The DWBC paper writes the same objective as E[log pi_theta(a|s) . pi_old(a|s)].)

What is implemented, and the choices the review leaves open:
  * the K members are one batched network (``EnsembleTanhGaussianPolicy``),
    trained together each step, each on its own minibatch of its own D^k;
    independent members, the same arithmetic as K separate trainers; with
    ``reinit_each_iteration`` (line 6) members and their Adam state start
    afresh every iteration;
  * D is split into K disjoint sets of transitions at random (``split=
    "transitions"``), or of whole episodes (``"episodes"``);
  * R = pi_old(a|s) is the ensemble's mixture *density* (continuous
    actions). By default the density of the pre-tanh action atanh(a)
    (``weight_space="pre_tanh"``): the density in the [-1, 1] box carries
    the tanh Jacobian 1/(1 - a^2), which depends on the action alone and is
    ~1e7 per dimension at the limits, so every saturated action (a random
    demonstrator's, mostly) would outweigh the rest of D by orders of
    magnitude whatever the ensemble says (``"action"`` keeps it, literally).
    Its scale is arbitrary, so by default it is divided by its mean over D
    (``normalize_weights``): the same direction of every update, a step size
    independent of the density's units; ``normalize_weights=False`` uses the
    raw density (log clamped at 80);
  * the returned policy is the ensemble; its deterministic action is the
    mean of the member modes (``act_mode="mean"``, the default: 86-90 on
    the reacher corpora against 74-86 in quick runs) or the member mode the
    mixture finds most likely (``"mode"``, closer to BCND's "the mode is the
    expert" but it switches between members from step to step).
BCND uses every episode (BCND-all, as the DWBC paper's baseline); labels and
returns are not used.

Defaults (K=5, M=2, L=2000, act_mode "mean") from quick runs (2 seeds) on the
reacher corpora and the pendulum history: the ensemble mean after iteration 1
(plain bagged BC) 84-100, after the first reweighted iteration 81-92, after the
second 80-89: reweighting by the ensemble's own density did not help on our
corpora (their flaws are systematic per episode, not the bounded noise around
one mode that BCND assumes), so M stays at the smallest value that is BCND.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from oil_nodes.learn.base import AlgorithmBase, seeded_init
from oil_nodes.learn.config import check, check_choice
from oil_nodes.learn.policy import EnsembleTanhGaussianPolicy
from oil_nodes.learn.stacked import Adam, Stack
from oil_nodes.learn.vision import VisionConfig


@dataclass
class Config(VisionConfig):
    members: int = 5  # K
    iterations: int = 2  # M: the first is plain BC of each member on its D^k, then one reweighted round
    steps_per_iteration: int = 2_000  # L: gradient steps of every member per iteration
    batch_size: int = 256  # N
    lr: float = 3e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    reinit_each_iteration: bool = True  # Algorithm 1 line 6
    split: str = "transitions"  # "transitions" | "episodes"
    normalize_weights: bool = True  # R / mean(R) over D
    weight_space: str = "pre_tanh"  # R = density of atanh(a) ("pre_tanh") | of a in [-1, 1] ("action")
    act_mode: str = "mean"  # "mean" of the member modes (default: scored better) | "mode" of the mixture
    hidden: tuple[int, ...] = (256, 256)
    fixed_std: float | None = None
    log_every: int = 500
    deterministic: bool = True

    def validate(self) -> None:
        check(self.members >= 1, f"bcnd.members must be >= 1, got {self.members}")
        check(self.iterations >= 1, f"bcnd.iterations must be >= 1, got {self.iterations}")
        check(self.steps_per_iteration >= 0, f"bcnd.steps_per_iteration must be >= 0, got {self.steps_per_iteration}")
        check(self.batch_size >= 1, f"bcnd.batch_size must be >= 1, got {self.batch_size}")
        check(self.lr > 0, f"bcnd.lr must be > 0, got {self.lr}")
        check_choice("bcnd.split", self.split, ("transitions", "episodes"))
        check_choice("bcnd.act_mode", self.act_mode, ("mode", "mean"))
        check_choice("bcnd.weight_space", self.weight_space, ("pre_tanh", "action"))
        check(len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden), f"bcnd.hidden: bad layer sizes {self.hidden}")
        check(self.log_every >= 1, f"bcnd.log_every must be >= 1, got {self.log_every}")


def bcnd_loss(policy: EnsembleTanhGaussianPolicy, obs_n: Tensor, act_unit: Tensor, weight: Tensor) -> Tensor:
    """-1/N sum_n log pi_theta^k(a_n|s_n) . R(s_n, a_n) of every member k; inputs [K, N, .],
    weight [K, N]; [K]. Members are independent, so their sum gives each its own gradient."""
    return -(policy.member_log_prob(obs_n, act_unit) * weight).mean(1)


class BCND(AlgorithmBase):
    name = "bcnd"
    Config = Config

    def __init__(self, dataset: Any, config: Config | dict | None = None, device: str | torch.device = "cpu",
                 seed: int = 0, seeds: Sequence[int] | None = None):
        super().__init__(dataset, config, device, seed, seeds)
        c, d = self.config, self.data
        M = c.members
        ids = d.episode_ids()
        self.all_index = d.index(ids)
        # Each seed splits D into M disjoint sets (from (seed, 7), on the CPU for the same split everywhere);
        # the table has one row per member of every seed, [K x M, width], padded with each row's first entry.
        subsets = []
        for seed in self.seeds:
            g = torch.Generator().manual_seed(seed * 1000 + 7)
            if c.split == "episodes":
                if len(ids) < M:
                    raise ValueError(f"bcnd: split 'episodes' needs >= members ({M}) episodes, the dataset has {len(ids)}")
                perm = ids[torch.randperm(len(ids), generator=g).numpy()]
                subsets += [d.index(np.sort(perm[m::M])) for m in range(M)]
            else:
                index = self.all_index
                if index.numel() < M:
                    raise ValueError(f"bcnd: {index.numel()} transitions cannot be split into {M} sets")
                perm = index[torch.randperm(index.numel(), generator=g).to(self.device)]
                subsets += [torch.sort(perm[m::M]).values for m in range(M)]
        self.subset_sizes = torch.tensor([s.numel() for s in subsets], device=self.device)
        width = int(self.subset_sizes.max())
        self.subset_table = torch.stack([torch.cat([s, s[:1].expand(width - s.numel())]) for s in subsets])
        self.member_weights = torch.ones(self.size, len(d), device=self.device)  # R(s, a) of each seed, per transition
        self.policies = self._stack(self._build, salt=1)  # K ensembles of M: one of K x M members
        self.optimizer = self._adam(self.policies, c.lr, c.betas, c.weight_decay)
        for st in self.states:
            st.update({"iteration": 0, "iteration_step": 0, "initialized": 0, "history": []})

    @property
    def weights(self) -> Tensor:
        """R(s, a) of the first seed, per transition of the dataset."""
        return self.member_weights[0]

    def _build(self) -> EnsembleTanhGaussianPolicy:
        c, d = self.config, self.data
        return EnsembleTanhGaussianPolicy(d.obs_dim, d.act_dim, c.members, c.hidden, c.fixed_std, act_mode=c.act_mode,
                                          encoder=self.encoder)

    def _stacks(self) -> dict[str, Stack]:
        return {"policy": self.policies}

    def _optimizers(self) -> dict[str, Adam]:
        return {"policy": self.optimizer}

    def _extra_tensors(self, k: int) -> dict[str, Tensor]:
        return {"weights": self.member_weights[k]}

    def _load_extra_tensors(self, k: int, tensors: dict[str, Tensor]) -> None:
        self.member_weights[k] = tensors["weights"].to(self.device)

    def _start_iteration(self) -> None:
        """Line 6: fresh members (seeded by (seed, iteration)) and fresh Adam state."""
        it = self.state["iteration"]
        if it > 0 and self.config.reinit_each_iteration:
            for k, seed in enumerate(self.seeds):
                self.policies.load_member(k, seeded_init(seed * 1000 + 100 + it, self._build).state_dict())
            self.optimizer.reset()
        for st in self.states:
            st["initialized"] = it + 1

    def _sample(self) -> tuple[Tensor, Tensor, Tensor]:
        """A minibatch of N pairs from every D^k of every seed: [K x M, N, .] and weights [K x M, N]."""
        c, K, M = self.config, self.size, self.config.members
        r = torch.cat([torch.rand(M, c.batch_size, generator=g, device=self.device, dtype=torch.float64)
                       for g in self.generators])
        sizes = self.subset_sizes.unsqueeze(1)
        pos = torch.minimum((r * sizes).long(), sizes - 1)
        pick = self.subset_table.gather(1, pos)
        weight = self.member_weights.gather(1, pick.view(K, M * c.batch_size)).view(K * M, c.batch_size)
        # Each seed's M x N rows get the random shift from that seed's generator.
        obs = self.data.observations(pick.view(K, M * c.batch_size), self.generators).view(K * M, c.batch_size, -1)
        return obs, self.data.act[pick], weight

    @torch.no_grad()
    def _update_weights(self) -> list[dict[str, float]]:
        """Line 14: R(s, a) = pi_old(a|s), each seed's ensemble mixture density, over all of D."""
        c, K, M = self.config, self.size, self.config.members
        policy = self.policies.module
        policy.eval()
        idx = self.all_index
        jac = c.weight_space == "action"
        logp = []
        chunk = self.data.chunk_size(65536, K * M)
        for i in range(0, idx.numel(), chunk):
            obs, act = self.data.obs[idx[i:i + chunk]], self.data.act[idx[i:i + chunk]]
            member = policy.member_log_prob(obs.unsqueeze(0).expand(K * M, -1, -1),
                                            act.unsqueeze(0).expand(K * M, -1, -1), jac)  # [K x M, n]
            logp.append(torch.logsumexp(member.view(K, M, -1), 1) - math.log(M))  # each seed's mixture
        logp = torch.cat(logp, 1)  # [K, N]
        policy.train()
        if c.normalize_weights:
            logw = logp - (torch.logsumexp(logp, 1, keepdim=True) - math.log(logp.shape[1]))  # R / mean(R), in log space
        else:
            logw = logp.clamp(max=80.0)
        self.member_weights = torch.zeros_like(self.member_weights)
        self.member_weights[:, idx] = torch.exp(logw)
        w = self.member_weights[:, idx]
        return [{"mean_log_density": float(logp[k].mean()), "weight_min": float(w[k].min()),
                 "weight_max": float(w[k].max()),
                 "weight_effective_fraction": float(w[k].sum() ** 2 / (w[k].numel() * (w[k] ** 2).sum()))}
                for k in range(K)]

    def run(self, callback: Callable[[dict], None] | None = None, should_stop: Callable[[], bool] = lambda: False) -> dict:
        c, st = self.config, self.state  # every seed follows the same schedule
        t0 = time.perf_counter()
        total = c.iterations * c.steps_per_iteration
        loss = None
        while st["iteration"] < c.iterations:
            if should_stop():  # also between iterations: the ensemble of the last one is the policy then
                break
            if st["initialized"] <= st["iteration"]:
                self._start_iteration()
            if st["iteration_step"] < c.steps_per_iteration:
                obs, act, w = self._sample()
                per_member = bcnd_loss(self.policies.module, obs, act, w)  # [K x M]
                self.optimizer.zero_grad()
                per_member.sum().backward()
                self.optimizer.step()
                loss = per_member.detach().view(self.size, c.members).sum(1)  # each seed's loss
                for s in self.states:
                    s["iteration_step"] += 1
                    s["step"] += 1
                if st["step"] % c.log_every == 0:
                    self._progress(callback, f"iteration {st['iteration']}", 0, total_steps=total, t0=t0,
                                   losses={"bcnd": loss}, iteration=st["iteration"])
                continue
            for s, stats in zip(self.states, self._update_weights()):
                s["history"].append({"iteration": s["iteration"], "end_step": s["step"], **stats})
                s["iteration"] += 1
                s["iteration_step"] = 0
        if loss is not None:
            self._record_losses({"bcnd": loss})
        for s in self.states:
            s["done"] = s["iteration"] >= c.iterations
        self._add_elapsed(t0)
        if st["done"]:
            self._progress(callback, "done", 0, total_steps=total, t0=None)
        return self._result([{**self.metrics(k), "iterations": [dict(h) for h in self.states[k]["history"]]}
                             for k in range(self.size)])
