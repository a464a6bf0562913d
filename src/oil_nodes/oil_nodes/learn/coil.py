"""COIL: Curriculum Offline Imitation Learning (Liu et al., NeurIPS 2021).

Algorithm 1 of the paper, top to bottom:

    initialise pi randomly; return filter V = 0
    if D comes from a single policy: pre-train pi with BC for T steps
    while D is not empty:
        for every trajectory tau_i in D:                       # neighbouring policy assessment
            tau_i(pi) = {pi(a_0|s_0), ..., pi(a_h|s_h)}, sorted ascending
            s(tau_i)  = the floor(beta h)-th of them          # the beta-quantile, beta = 0.05
        pick the N = min(N, |D|) trajectories with the highest s(tau); B = those only; D = D \\ picked
        for n = 1 .. L x N:  draw a batch of B from B;  theta <- theta - eta grad sum -log pi(a|s)
        V <- (1 - alpha) V + alpha min R(picked);   D = {tau in D | R(tau) >= V}   # return filter

Scoring is batched: one forward pass over every transition still in the pool
(chunked only beyond ``score_chunk`` rows), then a segmented quantile (one
stable sort by value, one by trajectory, a gather at each trajectory's
quantile index): no Python loop over steps or trajectories. We score with
log-densities (the order is the same as densities').

Several seeds (``seeds=[...]``) train as one batched policy, each with its
own pool, stage buffer, return filter and curriculum (``self.states[k]``):
every seed still in its curriculum takes one gradient step per iteration,
each from its own stage's trajectories, and a seed whose curriculum has ended
takes none (its rows of the batch are left out of the loss and of Adam).

Where the authors' code (apexrl/COIL at ef458de: rlkit/torch/coil/coil.py,
phase_offline/phase_offline_coil.py, data_management/
episodic_replay_buffer_coil.py) departs from the paper, each difference is
an option:

  ============================  =====================================  ====================================
  option                        paper                                  code
  ============================  =====================================  ====================================
  ``selection``                 "threshold": trajectories meeting      "top_n": the N best, no threshold
                                Eq. 8 E[1(pi(a|s) >= eps_c)] >= 1-beta  (the paper also says "we find N
                                i.e. s(tau) >= log eps_c = -epsilon     nearest policies that match (8)
                                (eps_c >= 1/exp(epsilon)), best N       instead of choosing eps_c")
  ``score_rule``                "paper": sorted[floor(beta T)]          "code": sorted[T - int(0.9545 T)]
                                                                        (the t_id-th largest; beta ~ .0455)
  ``score_jacobian``            True: pi(a|s), a in [-1, 1]             True (the same); False (ours, not
                                                                        theirs): the density of atanh(a),
                                                                        without the tanh Jacobian's bonus
                                                                        1/(1 - a^2) for actions at the limits
  ``filter_update``             "stage": after every stage              "epoch": once per 4 stages, with
                                                                        the min over the epoch's picks
  ``filter_init``               "zero": V = 0                           "data_min": V = min(0, min R(D))
  ``fixed_std``                 (not said)                              1.0 (no std head); None = learned
  ``betas``                     (not said)                              Adam (0.25, 0.999)
  ``normalize_observations``    (not said)                              False (raw observations)
  ``policy_init``               (not said)                              "rlkit" fanin init
  ============================  =====================================  ====================================

Defaults (chosen on our reacher/pendulum history corpora and checked on the
locomotion learning histories, see
``DEFAULTS_NOTE``): top_n selection, the paper's quantile rule, the paper's
per-stage filter, ``filter_init="data_min"`` (the paper's V = 0 assumes
positive returns: on the reacher, whose returns are all negative, the first
update V = alpha min R < 0 would already be near the best return and drop
almost every trajectory), Adam beta1 0.25 as the code, and -- unlike the
code -- a learned std and 2000 steps of BC pre-training.

In ``selection="threshold"`` mode, a stage where no trajectory meets the
threshold either takes the single most likely one (``threshold_fallback=
"closest"``, so the run still ends with an empty pool) or ends the
curriculum (``"stop"``); the stage record says how many qualified.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from oil_nodes.learn.base import AlgorithmBase
from oil_nodes.learn.bc import bc_update
from oil_nodes.learn.config import check, check_choice
from oil_nodes.learn.data import TransitionData
from oil_nodes.learn.policy import TanhGaussianPolicy, tanh_gaussian_log_prob
from oil_nodes.learn.preprocessing import Normalizer
from oil_nodes.learn.stacked import Adam, Stack
from oil_nodes.learn.vision import VisionConfig

CODE_QUANTILE = 0.9545  # the code's t_list[2]: the "2-sigma" level

DEFAULTS_NOTE = """\
Quick runs on the bundled history corpora (N=1, L=200, alpha=0.1, lr 1e-4,
last-iterate normalized score, 3-6 seeds; reacher 30 / pendulum 10 evaluation
episodes): fixed std 1.0 without pre-training (the code) 77 reacher / 27
pendulum; learned std 82 / 8; 2000 pre-training steps with fixed std 84 / 27;
with learned std 85 / 93 (the default). alpha 0.2-1.0, L 100-1000, N=2,
lr 3e-4 and the code's quantile rule were no better; the code's once-per-4-
stages filter gave 40 (reacher) / 44-88 (pendulum). On these corpora the
curriculum runs backwards: the least noisy trajectories (the best: skill
fades noise out) have the highest beta-quantile likelihood under any policy
whose mean is near theirs, so the best one is picked first and each next one
is a little worse, until the return filter stops it near the 30th percentile
of returns; the final policy owes much to the pre-training.

At the papers' scale (the SAC learning histories `final`, with the code's
medium-replay spec; raw return over 10 held-out episodes per seed) the
defaults hold: on walker2d (5 seeds) the learned std scores 1829 and the
code's fixed std 1.0 scores 456; 2000 steps of pre-training score 2126, within
the seeds' spread. The filter update is the one choice the data splits on: the
code's once-per-4-stages filter scores 3102 on walker2d (the per-stage filter
climbs to its best episodes in 72-142 stages and empties the pool after 3.6k-7.1k
gradient steps; BC on its top 10 % scores 3716) but 2085 on hopper and 7537 on
halfcheetah (3 seeds each; the per-stage default 2888 and 8766). The per-stage
default stays; where the curriculum ends before the policy has learned (few
stages, a high filter), try filter_update "epoch". On walker2d's recorded
1M-step history (`final`) no option rescues COIL (5 seeds each): the
defaults 337, the code's filter 624, score_jacobian False 538, and
loops_per_trajectory 200 at lr 1e-4 1284 (one seed 4260, three fall within
230 steps); BC on the top 10 % scores 4095 there."""


@dataclass
class Config(VisionConfig):
    num_trajectories: int = 1  # N: trajectories picked per stage (code specs: 1-10 on MuJoCo)
    loops_per_trajectory: int = 200  # L: L x N gradient steps per stage (code specs: 50-800)
    alpha: float = 0.1  # return filter rate, V <- (1 - alpha) V + alpha min R (code specs: 0.1-0.2)
    beta: float = 0.05  # the likelihood quantile of the neighbouring assessment
    batch_size: int = 256
    lr: float = 1e-4  # code specs: 3e-5 or 1e-4
    betas: tuple[float, float] = (0.25, 0.999)  # code: beta1 = 0.25 in every spec
    weight_decay: float = 0.0
    pretrain_steps: int = 2000  # T: BC on all of D first ("if D is collected by a single policy"); 0: none
    selection: str = "top_n"  # "top_n" (code) | "threshold" (paper Eq. 8 with eps_c = exp(-epsilon))
    epsilon: float = 5.0  # selection "threshold": the KL bound epsilon; log eps_c = -epsilon
    threshold_fallback: str = "closest"  # threshold mode, nothing qualifies: "closest" (take the best one) | "stop"
    score_rule: str = "paper"  # "paper": sorted[floor(beta T)] | "code": sorted[T - int(0.9545 T)]
    score_jacobian: bool = True  # paper and code: pi(a|s) of a in [-1, 1]; False: density of atanh(a) (ours)
    filter_update: str = "stage"  # "stage" (paper) | "epoch" (code: every stages_per_epoch stages)
    stages_per_epoch: int = 4  # filter_update "epoch": the code's 10000 / 2500
    filter_init: str = "data_min"  # "data_min" (code: min(0, min R(D))) | "zero" (paper: V = 0)
    fixed_std: float | None = None  # None: learned std (our default); code: 1.0 (no std head)
    hidden: tuple[int, ...] = (256, 256)
    policy_init: str = "torch"  # "torch" | "rlkit" (code's fanin init)
    normalize_observations: bool = True  # code: False (scale_env_with_demo_stats: false)
    max_stages: int = 4000  # code: 1000 epochs x 4 stages
    score_chunk: int = 262_144  # rows per forward pass when scoring the pool
    log_every: int = 500
    deterministic: bool = True

    def validate(self) -> None:
        check(self.num_trajectories >= 1, f"coil.num_trajectories must be >= 1, got {self.num_trajectories}")
        check(self.loops_per_trajectory >= 1, f"coil.loops_per_trajectory must be >= 1, got {self.loops_per_trajectory}")
        check(0.0 <= self.alpha <= 1.0, f"coil.alpha must be in [0, 1], got {self.alpha}")
        check(0.0 <= self.beta < 1.0, f"coil.beta must be in [0, 1), got {self.beta}")
        check(self.batch_size >= 1, f"coil.batch_size must be >= 1, got {self.batch_size}")
        check(self.lr > 0, f"coil.lr must be > 0, got {self.lr}")
        check(self.pretrain_steps >= 0, f"coil.pretrain_steps must be >= 0, got {self.pretrain_steps}")
        check_choice("coil.selection", self.selection, ("top_n", "threshold"))
        check(self.epsilon >= 0, f"coil.epsilon must be >= 0, got {self.epsilon}")
        check_choice("coil.threshold_fallback", self.threshold_fallback, ("closest", "stop"))
        check_choice("coil.score_rule", self.score_rule, ("paper", "code"))
        check_choice("coil.filter_update", self.filter_update, ("stage", "epoch"))
        check(self.stages_per_epoch >= 1, f"coil.stages_per_epoch must be >= 1, got {self.stages_per_epoch}")
        check_choice("coil.filter_init", self.filter_init, ("data_min", "zero"))
        check_choice("coil.policy_init", self.policy_init, ("torch", "rlkit"))
        check(self.max_stages >= 1, f"coil.max_stages must be >= 1, got {self.max_stages}")
        check(self.score_chunk >= 1, f"coil.score_chunk must be >= 1, got {self.score_chunk}")
        check(self.log_every >= 1, f"coil.log_every must be >= 1, got {self.log_every}")


def quantile_index(lengths: Tensor, beta: float, rule: str) -> Tensor:
    """Per trajectory of T steps, the index into its ascending-sorted
    likelihoods that gives s(tau): floor(beta T) (paper) or T - int(0.9545 T)
    (code: np.partition(logp, -t_id)[-t_id]; the minimum when t_id = 0)."""
    if rule == "paper":
        k = torch.floor(lengths.double() * beta).long()
    else:
        t_id = torch.floor(lengths.double() * CODE_QUANTILE).long()
        k = torch.where(t_id > 0, lengths - t_id, torch.zeros_like(lengths))
    return torch.minimum(k, lengths - 1).clamp_min(0)


def segmented_quantile(values: Tensor, seg: Tensor, lengths: Tensor, k: Tensor) -> Tensor:
    """For P contiguous segments of ``values`` (segment ids ``seg``, sizes
    ``lengths``), the k[i]-th smallest value of segment i, batched."""
    order = torch.argsort(values, stable=True)
    order = order[torch.argsort(seg[order], stable=True)]  # by segment, ascending value within
    offsets = torch.cumsum(lengths, 0) - lengths
    return values[order][offsets + k]


def _step_log_likelihood(policy: torch.nn.Module, obs_n: Tensor, act_unit: Tensor, jacobian: bool) -> Tensor:
    if jacobian:
        return policy.log_prob(obs_n, act_unit)
    mu, log_std = policy(obs_n)
    return tanh_gaussian_log_prob(mu, log_std, act_unit, policy.action_eps, jacobian=False).sum(-1)


@torch.no_grad()
def neighbouring_scores(policy: torch.nn.Module, data: TransitionData, episode_ids: list[int], beta: float,
                        rule: str = "paper", chunk: int = 262_144, jacobian: bool = True) -> np.ndarray:
    """s(tau) for every trajectory of ``episode_ids``: the beta-quantile of its
    per-step log pi(a|s) under ``policy``, in one batched pass (``jacobian=False``:
    the density of the pre-tanh action atanh(a) instead of a's)."""
    if not episode_ids:
        return np.zeros(0)
    index, seg, lengths = data.segments(episode_ids)
    was_training = policy.training
    policy.eval()
    chunk = data.chunk_size(chunk, getattr(policy, "members", 1))
    logp = torch.cat([_step_log_likelihood(policy, data.obs[index[i:i + chunk]], data.act[index[i:i + chunk]], jacobian)
                      for i in range(0, index.numel(), chunk)])
    policy.train(was_training)
    scores = segmented_quantile(logp, seg, lengths, quantile_index(lengths, beta, rule))
    return scores.double().cpu().numpy()


class COIL(AlgorithmBase):
    name = "coil"
    Config = Config
    shared_schedule = False

    def __init__(self, dataset: Any, config: Config | dict | None = None, device: str | torch.device = "cpu",
                 seed: int = 0, seeds: Sequence[int] | None = None):
        super().__init__(dataset, config, device, seed, seeds)
        c, d = self.config, self.data
        self.policies = self._stack(lambda: TanhGaussianPolicy(d.obs_dim, d.act_dim, c.hidden, c.fixed_std,
                                                               init=c.policy_init, encoder=self.encoder), salt=1)
        self.optimizer = self._adam(self.policies, c.lr, c.betas, c.weight_decay)
        self.all_index = d.index(d.episode_ids())
        pool = [int(i) for i in d.episode_ids()]
        v0 = 0.0 if c.filter_init == "zero" else min(0.0, float(d.returns[pool].min()))
        for st in self.states:  # each seed its own pool and curriculum
            st.update({
                "phase": "pretrain" if c.pretrain_steps > 0 else "curriculum",
                "pretrain_step": 0,
                "pool": list(pool),  # trajectories left in D
                "buffer": [],  # this stage's picked trajectories (the replay buffer B)
                "in_stage": False,
                "stage": 0,  # stages started
                "stage_step": 0,
                "stage_steps": 0,  # L x N of the current stage
                "return_filter": v0,
                "epoch_min": None,  # filter_update "epoch": min return picked in this epoch so far
                "stages": [],  # one record per stage (picked, their returns and scores, filter, dropped)
            })
        self._buffer_index: list[Tensor | None] = [None] * self.size

    def _stacks(self) -> dict[str, Stack]:
        return {"policy": self.policies}

    def _optimizers(self) -> dict[str, Adam]:
        return {"policy": self.optimizer}

    def _make_normalizer(self, dataset: Any) -> Normalizer:
        if not self.config.normalize_observations:
            return Normalizer.identity(len(dataset.stats["observations"]["mean"]))
        return super()._make_normalizer(dataset)

    def load_member_state_dict(self, k: int, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
        super().load_member_state_dict(k, tensors, meta)
        self._buffer_index[k] = None

    # -- the curriculum (of seed k) ----------------------------------------------
    def scores(self, episode_ids: list[int] | None = None, k: int = 0) -> np.ndarray:
        """s(tau) of ``episode_ids`` (default: seed k's pool) under seed k's current policy."""
        ids = self.states[k]["pool"] if episode_ids is None else list(episode_ids)
        return neighbouring_scores(self.member_module("policy", k), self.data, ids, self.config.beta,
                                   self.config.score_rule, self.config.score_chunk, self.config.score_jacobian)

    def _select(self, k: int) -> bool:
        """Start a stage: pick the N most likely trajectories of the pool. False: the curriculum ends."""
        c, st = self.config, self.states[k]
        pool = st["pool"]
        scores = self.scores(pool, k)
        order = np.argsort(-scores, kind="stable")  # highest s(tau) first; ties by pool order
        qualified = len(pool)
        if c.selection == "threshold":
            ok = scores >= -c.epsilon  # log eps_c = -epsilon
            qualified = int(ok.sum())
            order = order[ok[order]]
            if qualified == 0:
                if c.threshold_fallback == "stop":
                    st["stop_reason"] = "no trajectory in the pool meets the likelihood threshold"
                    return False
                order = np.argsort(-scores, kind="stable")[:1]
        chosen = order[: min(c.num_trajectories, len(order))]
        picked = [pool[i] for i in chosen]
        taken = set(picked)
        st["pool"] = [e for e in pool if e not in taken]
        st["buffer"] = picked
        st["in_stage"] = True
        st["stage_step"] = 0
        st["stage_steps"] = c.loops_per_trajectory * len(picked)
        st["stages"].append({
            "stage": st["stage"],
            "start_step": st["step"],
            "picked": picked,
            "picked_returns": [float(self.data.returns[e]) for e in picked],
            "picked_scores": [float(scores[i]) for i in chosen],
            "qualified": qualified,
            "pool_before": len(pool),
        })
        self._buffer_index[k] = None
        return True

    def _end_stage(self, k: int) -> None:
        """Return filter: V <- (1 - alpha) V + alpha min R(picked); drop R < V from the pool."""
        c, st = self.config, self.states[k]
        rec = st["stages"][-1]
        m = min(rec["picked_returns"])
        update = True
        if c.filter_update == "epoch":
            st["epoch_min"] = m if st["epoch_min"] is None else min(st["epoch_min"], m)
            update = (st["stage"] + 1) % c.stages_per_epoch == 0
            m = st["epoch_min"]
        dropped: list[int] = []
        if update:
            v = (1.0 - c.alpha) * st["return_filter"] + c.alpha * m
            st["return_filter"] = v
            dropped = [e for e in st["pool"] if self.data.returns[e] < v]
            st["pool"] = [e for e in st["pool"] if self.data.returns[e] >= v]
            st["epoch_min"] = None
        rec.update({"return_filter": st["return_filter"], "filter_updated": update, "dropped": dropped,
                    "pool_after": len(st["pool"]), "end_step": st["step"]})
        st["in_stage"] = False
        st["buffer"] = []
        st["stage"] += 1
        self._buffer_index[k] = None

    def _advance(self, k: int, should_stop: Callable[[], bool], progress: Callable[[int, str], None]) -> str:
        """Bring seed k to its next gradient step: "step" (its batch comes from
        ``self._batch_index(k)``), "done" (its curriculum ended) or "stop"
        (``should_stop`` asked, between two stages)."""
        c, st = self.config, self.states[k]
        while True:
            if st["phase"] == "pretrain":  # BC on the whole dataset
                if st["pretrain_step"] >= c.pretrain_steps:
                    st["phase"] = "curriculum"
                    continue
                return "step"
            if not st["in_stage"]:
                if st["pool"] and st["stage"] < c.max_stages and should_stop():
                    return "stop"  # between stages: the next selection is made on resuming
                if not st["pool"] or st["stage"] >= c.max_stages or not self._select(k):
                    st.setdefault("stop_reason", "the pool is empty" if not st["pool"] else "max_stages reached")
                    st["done"] = True
                    return "done"
            if st["stage_step"] < st["stage_steps"]:  # BC on this stage's trajectories only
                return "step"
            self._end_stage(k)
            progress(k, f"stage {st['stage'] - 1} done")

    def _batch_index(self, k: int) -> Tensor:
        st = self.states[k]
        if st["phase"] == "pretrain":
            return self.all_index
        if self._buffer_index[k] is None:
            self._buffer_index[k] = self.data.index(st["buffer"])
        return self._buffer_index[k]

    def run(self, callback: Callable[[dict], None] | None = None, should_stop: Callable[[], bool] = lambda: False) -> dict:
        """Every seed's curriculum, one gradient step of each unfinished seed at a time."""
        c = self.config
        t0 = time.perf_counter()
        last: list = []  # the latest losses and the seeds they are of (read only when reported: no sync per step)

        def record() -> None:
            if last:
                self._record_losses({"bc": last[0][last[1]]}, last[1])

        def progress(k: int, stage: str) -> None:
            if k == 0:  # reports follow the first seed
                st = self.states[0]
                record()
                self._progress(callback, stage, len(st["pool"]), st["return_filter"], 0, t0, None,
                               curriculum_stage=st["stage"])

        while True:
            stepping, stopped = [], False
            for k, st in enumerate(self.states):
                if st["done"]:
                    continue
                outcome = self._advance(k, should_stop, progress)
                if outcome == "stop":
                    stopped = True
                    break
                if outcome == "step":
                    stepping.append(k)
            if stopped or not stepping or should_stop():
                break
            indices = [self._batch_index(k) if k in stepping else self.all_index for k in range(self.size)]
            gens = self.generators
            obs, act = self.data.sample_members([indices[k] for k in stepping], c.batch_size, [gens[k] for k in stepping])
            if len(stepping) < self.size:  # finished seeds take no step: their rows only fill the batch
                fill_o = obs[:1].expand(self.size, -1, -1).clone()
                fill_a = act[:1].expand(self.size, -1, -1).clone()
                fill_o[stepping], fill_a[stepping] = obs, act
                obs, act = fill_o, fill_a
            loss = bc_update(self.policies.module, self.optimizer, obs, act, None if len(stepping) == self.size
                             else stepping)
            last[:] = [loss, stepping]
            for k in stepping:
                st = self.states[k]
                st["pretrain_step" if st["phase"] == "pretrain" else "stage_step"] += 1
                st["step"] += 1
            st0 = self.states[0]
            if 0 in stepping and st0["step"] % c.log_every == 0:
                progress(0, "pretrain" if st0["phase"] == "pretrain" else f"stage {st0['stage']}")
        record()
        self._add_elapsed(t0)
        if self.states[0]["done"]:
            st0 = self.states[0]
            self._progress(callback, "done", len(st0["pool"]), st0["return_filter"], st0["step"], None)
        return self._result([self.metrics(k) for k in range(self.size)])

    def metrics(self, k: int = 0) -> dict[str, Any]:
        st = self.states[k]
        return {**super().metrics(k), "stages": [dict(s) for s in st["stages"]], "num_stages": len(st["stages"]),
                "pool_size": len(st["pool"]), "return_filter": float(st["return_filter"]),
                "order": [e for s in st["stages"] for e in s["picked"]], "stop_reason": st.get("stop_reason", "")}
