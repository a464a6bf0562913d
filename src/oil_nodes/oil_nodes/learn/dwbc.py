"""DWBC: Discriminator-Weighted Behavior Cloning (Xu et al., ICML 2022).

Two tasks learned together on a small expert set D_e (episodes labelled
expert) and a large unlabelled set D_o (everything else; it may hold expert
data too):

Discriminating task (PU learning, class prior eta), on (s, a, log pi(a|s)):

    L_d = eta E_{D_e}[-log d(s,a,log pi)] + E_{D_o}[-log(1 - d(s,a,log pi))]
          - eta E_{D_e}[-log(1 - d(s,a,log pi))]

BC task, weighted by the discriminator (from the paper's Theorem 3.1):

    L_pi = alpha E_{D_e}[-log pi] - E_{D_e}[-log pi . eta / (d (1 - d))] + E_{D_o}[-log pi . 1 / (1 - d)]

i.e. behaviour-cloning weights  alpha - eta/(d(1-d))  on D_e and  1/(1-d)  on D_o.

As the code does (ryanxhr/DWBC at a1e9d8a, algos/DWBC.py):
log pi enters d per action dimension, clipped to [-20, 10], rescaled to [0, 1]
and detached (no gradient from d reaches pi; pi's influence on d is the
corrective term above); d is computed once per step and its detached value
weights the policy loss; batches are 256 from D_e plus 256 from D_o; policy
Adam lr 1e-4 with weight decay 0.005, discriminator Adam lr 1e-4; states
normalised by the mean/std of D_e u D_o with std + 1e-3.

Where the code departs from the paper, options:

  ======================  ===========================  ===================================================
  option                  paper                        code
  ======================  ===========================  ===================================================
  ``weights``             "paper": alpha - eta/(d(1-d)) "code": the +1/-1 terms, i.e. alpha - 1 - eta/(d(1-d))
                          and 1/(1-d)                  on D_e and 1/(1-d) - 1 = d/(1-d) on D_o (issue #2 asks
                                                       why; unanswered)
  ``d_clip``              None                         (0.1, 0.9): d clipped inside the discriminator
                                                       (so it also stops d's gradient there)
  ``zero_low_d``          False                        True: d_o set to 0 where d_o < 0.5 before the weight
                                                       (weight 0 with code weights, 1 with paper weights)
  ``d_update_every``      1 (learned together)         100: the discriminator steps once per 100 policy
                                                       steps (from the 100th)
  ``pu_divide_by_eta``    False                        True in the released code (L_d / eta; with Adam a
                                                       near no-op)
  ======================  ===========================  ===================================================

Without ``d_clip``, d is kept in [1e-6, 1 - 1e-6] for the logs; the paper
weights can then turn negative on D_e (where d(1-d) < eta/alpha), which is
the paper's formula taken at its word.

Defaults: see ``DEFAULTS_NOTE`` (set from quick runs on our mixed corpora, and checked at
the papers' scale on hopper and walker2d).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from oil_nodes.learn.base import AlgorithmBase
from oil_nodes.learn.config import check, check_average, check_choice
from oil_nodes.learn.data import failed_episodes
from oil_nodes.learn.policy import TanhGaussianPolicy
from oil_nodes.learn.stacked import Adam, Stack
from oil_nodes.learn.vision import ConvEncoder, VisionConfig

LOG_PI_MIN, LOG_PI_MAX = -20.0, 10.0  # code: LOG_PI_NORM_MIN / MAX

DEFAULTS_NOTE = """\
Defaults follow the released code (weights "code", d_clip (0.1, 0.9),
zero_low_d, alpha 7.5, eta 0.5) except d_update_every: 10, not the code's 100.
The code steps d once per 100 policy steps over 5e5 steps (5,000 d steps); at
our 10k policy steps that is 100 d steps, and d stays half trained (mean d
0.77 on D_e, 0.50 on D_o): reacher_mixed scored 74 +- 5 over 5 seeds
(algo_bench). Once per 10 steps (1,000 d steps) d separates the sets (0.89 /
0.15) and scored 85, 81, 75 on seeds 0-2; every step lets d memorise the 100
labelled reacher transitions (d at the clip bounds, every unlabelled sample
zeroed: DWBC becomes BC-expert) and swung between seeds (85, 53, 86). Quick
runs could not separate the code's weights from the paper's with clipping
(79 vs 80 reacher, 6 vs 4 pendulum); the paper's weights without clipping
diverge (-150: the expert weight alpha - eta/(d(1-d)) turns negative as
d -> 1).

At the papers' scale the defaults stand (hopper expert_random_4: 4 labelled
experts, 6 unlabelled ones and 1000 random episodes in D_o; 1e5 steps, 5
seeds; benchmarks/paper_bench.py and dwbc_weights.py). d_update_every 10
scored 2235 +- 820 and the code's 100 scored 2088 +- 796, within each other's
spread, with different seeds weak. Under both, every seed's d is right: about
0.9 on D_e, 0.81-0.88 on the unlabelled experts and 0.10-0.11 on random
transitions (under 1 % of which reach d = 0.5), so 98.5-99.2 % of D_o's weight
falls on the unlabelled experts. The seeds also fit alike (action MSE
0.026-0.027 on D_e). DWBC thus becomes BC on all the expert episodes, and BC on
those 10 (2627 +- 321) is itself under BC on the 4 labelled ones: the weak
seeds are the closed loop's spread, not misjudged data, so no cap on the
unlabelled weights was adopted. The same defaults beat both baselines on
hopper expert_medium_4 (91.6 against BC-expert's 40.4) and walker2d
expert_random_4 / expert_medium_4 (59.6 / 84.7 against 50.3 / 56.3; 3 seeds
each; on a rebuild of expert_random_4, 5 seeds, 77.8 against 44.2) and
halfcheetah expert_random_4 (38.2 against 19.3, 5 seeds), with d as right there
(0.10 on the random or medium episodes). On
hopper expert_medium_7 BC-expert wins (86.2 against 82.5, 5 seeds), though the
same 7 labelled episodes give it 66.5 on expert_random_7; the weakest seed of
each scores like the 3 labelled episodes that fall.

The fixes for that spread (hopper expert_random_4, 1e5 steps, 5 seeds, paper.json's
variants; the target: no seed under 80 % of the best, a mean at least dwbc's and
BC-expert's 2879) did not meet it, so none is a default or has a name of its own:
unlabelled_weight_cap 1.0 scored 2242 +- 852 (weakest seed 35 % of the best),
labelled_weight_floor 9.0 2233 +- 385 (58 %: half the defaults' spread, the same
mean), d_update_every 100 2088 +- 796 (29 %), the defaults 2235 +- 820 (40 %).
Under the cap and the floor d stays right (0.89-0.90 on D_e, 0.10 on random
transitions, 0.62-0.72 on the unlabelled experts) and 99 % of D_o's weight falls on
the unlabelled experts. d_clip_on unlabelled wrecks the policy: 6 +- 6 (seeds -1 to 16). D_e's
d, free of the clip, runs to 1.0, so its weight alpha - eta / (d (1 - d)) falls to
-4.9e5 and the policy is driven away from the labelled actions (log pi on D_e
-2.7e6). The clip on D_e is what keeps the released weights sane. On hopper
expert_medium_7 the floor of 9 scored 2597 +- 651 (80.4; weakest seed 49 % of the
best) against the defaults' 2666 +- 586 (82.5) and BC-expert's 2785 +- 778 (86.2),
d as right as under the defaults (0.90 on D_e, 0.10 on the medium episodes). There the
code's schedule (d_update_every 100) meets the target: 2974 +- 187 (92.0; 2755 to 3193,
weakest seed 86 % of the best), above the defaults and BC-expert. Its d is less sharp (0.86
on D_e, 0.15 on the medium episodes), so 33 to 54 % of D_o's weight falls on the medium
episodes; on expert_random_4 the same schedule's weakest seed is 29 % of the best.
d_clip_on unlabelled wrecks it there too (4 +- 1, D_e's weight -4.8e5).

Nor is the spread the last step's wander: a moving average of the policy's weights
(policy_average 0.9999, which the checkpoint then holds) scored 2140 +- 649 on hopper
expert_random_4 (weakest seed 46 % of the best). It is the demonstrator's. The weak seeds
fall: their episodes under 2000 end terminated after 340 to 740 steps. The expert
snapshot fell too, in 4 of the 10 episodes of the corpus's expert pool (after 349, 364,
519 and 790 steps): one of the 4 labelled there, 3 of the 7 on expert_medium_7. BC on the
3 labelled episodes that ran their time (bc_expert with exclude_failed) scored 3173 +- 22
over 5 seeds (98.1), every episode standing. exclude_failed (learn.data.failed_episodes)
leaves such episodes out of D_e and D_o; the trainer warns of them. DWBC with it on hopper
expert_random_4: 2918 +- 515 (90.3; 3146, 3181, 1889, 3156, 3219), above the defaults and
BC-expert, but seed 2 still falls in 7 of 10 episodes. There D_o keeps only the 3 unlabelled
experts that stood (the random episodes all fall), d is 0.75 on D_e and 0.35 on them, and
seed 2's d, weights and fit (action MSE 0.024 on D_e) match the others': DWBC is weighted
BC on 6 standing experts there, and one seed of 5 still falls. On hopper expert_medium_7
it scored 3186 +- 19 (98.5; 3168 to 3212, every episode standing) against the defaults'
82.5 and BC-expert's 86.2 (BC-expert with the option, on the 4 labelled that stood: 2981 +-
152, 92.2, 5 of its 50 episodes falling); there too every medium episode fell and was left
out, so D_o held the 2 unlabelled experts that stood. On hopper the option thus does the discriminator's work
before it starts: it meets the target on expert_medium_7, not on expert_random_4 (weakest
seed 59 % of the best). The cap of 1 on the unlabelled weight scored 2895 +- 229 on
expert_medium_7 (89.6; weakest seed 79.9 % of the best), a hair short of the target there,
far on expert_random_4 (35 %).

On walker2d expert_random_4 exclude_failed does harm: 3283 +- 1071 (71.5; 4070, 3523, 1211,
3473, 4138) against the defaults' 3572 +- 375 (77.8), seed 2 falling in 7 of 10 episodes.
There every random episode and 3 of the 6 unlabelled experts end terminated and are left
out, so D_o holds 3 experts (d 0.76-0.80 on D_e, 0.39-0.42 on D_o, both weights about 2),
where the defaults keep the random episodes in D_o at a small weight. The cap and the
floor do harm there too: 1992 +- 1399 (43.4; 107 to 3583) and 2186 +- 1329 (47.6; 792 to
4402). The defaults weigh the unlabelled experts' transitions 7.95 (d 0.81) against the
labelled ones' 0.95; the cap (0.71-0.75) and the floor (9 on D_e, 5.3-5.8 on D_o's
experts) both shift the weight to the 4 labelled episodes, which the policy then fits
closer (action MSE 0.017-0.018 against 0.023-0.025) and the unlabelled ones worse
(0.060-0.067 against 0.043-0.046), and more seeds fall. Yet the code's schedule
(d_update_every 100), which weighs those experts more (8.4-8.5, d 0.87) and fits them
closer (0.030-0.033), spreads too: 2739 +- 1191 (59.6; 4472, 1119, 2751, 1822, 3529). So
on walker2d every fix run spreads more than the defaults, whichever way it moves the
weight, and the defaults' own weakest seed (3101 of 3944, 79 %) is just under the target.
No fix run so far meets the target on the three corpora, so exclude_failed stays an
option, not a default, and no option set has a name of its own."""


@dataclass
class Config(VisionConfig):
    alpha: float = 7.5  # code: 7.5 in run_dwbc.sh for every setting
    eta: float = 0.5  # the class prior of the PU objective
    steps: int = 10_000  # policy gradient steps (code: 5e5 on D4RL; our corpora hold 1.5k-5k transitions)
    batch_size: int = 256  # from D_e, and as many again from D_o
    lr: float = 1e-4  # policy
    weight_decay: float = 0.005  # policy
    d_lr: float = 1e-4  # discriminator
    betas: tuple[float, float] = (0.9, 0.999)
    pu: bool = True  # False: the plain discriminator loss E_e[-log d] + E_o[-log(1-d)] (code --no_pu)
    weights: str = "code"  # "paper" | "code" (the +1/-1 terms)
    d_clip: tuple[float, float] | None = (0.1, 0.9)  # code; None: no clipping (paper)
    zero_low_d: bool = True  # code: d_o < 0.5 -> 0 in the D_o weight
    d_update_every: int = 10  # code: 100 (over 5e5 steps); 1: every step (paper). See DEFAULTS_NOTE
    pu_divide_by_eta: bool = False  # released code divides L_d by eta
    # Fixes tried for the spread between seeds (none in the paper or the code; see DEFAULTS_NOTE):
    unlabelled_weight_cap: float | None = None  # D_o's weights at most this (code weights: up to 9 at d's clip)
    labelled_weight_floor: float | None = None  # D_e's weights at least this (code weights: 0.94 at d's clip)
    d_clip_on: str = "both"  # "unlabelled": d_clip on D_o only; D_e's d runs free in the loss and the weights
    logpi_per_dim: bool = True  # code: log pi per action dimension into d; False: the summed log pi
    logpi_normalize: bool = True  # code: clip to [-20, 10] and rescale to [0, 1]
    hidden: tuple[int, ...] = (256, 256)
    fixed_std: float | None = None
    policy_average: float | None = None  # as bc's (d keeps learning against the last step's policy)
    exclude_failed: bool = False  # as bc's: D_e's and D_o's failed episodes (each against its own median) left out
    log_every: int = 500
    deterministic: bool = True

    def validate(self) -> None:
        check(self.eta > 0, f"dwbc.eta must be > 0, got {self.eta}")
        check(self.steps >= 0, f"dwbc.steps must be >= 0, got {self.steps}")
        check(self.batch_size >= 1, f"dwbc.batch_size must be >= 1, got {self.batch_size}")
        check(self.lr > 0 and self.d_lr > 0, f"dwbc.lr and d_lr must be > 0, got {self.lr}, {self.d_lr}")
        check_choice("dwbc.weights", self.weights, ("paper", "code"))
        if self.d_clip is not None:
            check(len(self.d_clip) == 2 and 0.0 <= self.d_clip[0] < self.d_clip[1] <= 1.0,
                  f"dwbc.d_clip must be (low, high) with 0 <= low < high <= 1, or null; got {self.d_clip}")
        check(self.d_update_every >= 1, f"dwbc.d_update_every must be >= 1, got {self.d_update_every}")
        check(self.unlabelled_weight_cap is None or self.unlabelled_weight_cap > 0,
              f"dwbc.unlabelled_weight_cap must be > 0 or null, got {self.unlabelled_weight_cap}")
        check_choice("dwbc.d_clip_on", self.d_clip_on, ("both", "unlabelled"))
        check(self.d_clip_on == "both" or self.d_clip is not None, "dwbc.d_clip_on unlabelled needs a d_clip")
        check(len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden), f"dwbc.hidden: bad layer sizes {self.hidden}")
        check(self.log_every >= 1, f"dwbc.log_every must be >= 1, got {self.log_every}")
        check_average("dwbc.policy_average", self.policy_average)


class Discriminator(nn.Module):
    """d(s, a, log pi(a|s)): (s, a) -> 128 and log pi -> 128, ReLU, concatenated,
    -> 256 ReLU -> 1, sigmoid, clipped to ``clip`` (the code's network).

    ``forward`` takes the policy's per-dimension log pi ([B, act_dim], as
    ``policy.log_prob_per_dim`` gives it) and makes its input feature itself
    (``logpi_features``: detached; summed over dimensions unless
    ``logpi_per_dim``; clipped and rescaled if ``logpi_normalize``), so a
    checkpoint's discriminator scores any candidate policy the same way:
    ``d(obs_n, act_unit, candidate.log_prob_per_dim(obs_n_candidate, act_unit))``.
    """

    def __init__(self, obs_dim: int, act_dim: int, clip: Sequence[float] | None = (0.1, 0.9),
                 logpi_per_dim: bool = True, logpi_normalize: bool = True, encoder: dict[str, Any] | None = None):
        super().__init__()
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        # With cameras: its own encoder of the policy's shape, so it sees the same kind of observation features.
        self.encoder = ConvEncoder(encoder) if encoder else None
        features = self.encoder.out_dim if self.encoder else self.obs_dim
        self.logpi_per_dim, self.logpi_normalize = bool(logpi_per_dim), bool(logpi_normalize)
        self.clip = (1e-6, 1.0 - 1e-6) if clip is None else (float(clip[0]), float(clip[1]))
        self.fc1_1 = nn.Linear(features + self.act_dim, 128)
        self.fc1_2 = nn.Linear(self.act_dim if self.logpi_per_dim else 1, 128)
        self.fc2 = nn.Linear(256, 256)
        self.fc3 = nn.Linear(256, 1)

    def config(self) -> dict[str, Any]:
        out = {"obs_dim": self.obs_dim, "act_dim": self.act_dim, "clip": list(self.clip),
               "logpi_per_dim": self.logpi_per_dim, "logpi_normalize": self.logpi_normalize}
        return {**out, "encoder": self.encoder.config} if self.encoder else out

    def logit(self, obs_n: Tensor, act_unit: Tensor, log_pi_per_dim: Tensor) -> Tensor:
        """[B]: log(d / (1 - d)) before the sigmoid and the clip."""
        f = logpi_features(log_pi_per_dim, self.logpi_per_dim, self.logpi_normalize)
        if self.encoder is not None:
            obs_n = self.encoder(obs_n)
        h = torch.cat([F.relu(self.fc1_1(torch.cat([obs_n, act_unit], -1)), inplace=True),
                       F.relu(self.fc1_2(f), inplace=True)], -1)
        return self.fc3(F.relu(self.fc2(h), inplace=True)).squeeze(-1)

    def forward(self, obs_n: Tensor, act_unit: Tensor, log_pi_per_dim: Tensor) -> Tensor:
        """[B]: d in [clip]."""
        return torch.sigmoid(self.logit(obs_n, act_unit, log_pi_per_dim)).clamp(*self.clip)


def logpi_features(log_pi_per_dim: Tensor, per_dim: bool = True, normalize: bool = True) -> Tensor:
    """The discriminator's log pi input, detached: per dimension (or summed),
    clipped to [-20, 10] and rescaled to [0, 1] (code)."""
    x = log_pi_per_dim.detach()
    if not per_dim:
        x = x.sum(-1, keepdim=True)
    if normalize:
        x = (x.clamp(LOG_PI_MIN, LOG_PI_MAX) - LOG_PI_MIN) / (LOG_PI_MAX - LOG_PI_MIN)
    return x


def discriminator_loss(d_e: Tensor, d_o: Tensor, eta: float, pu: bool = True) -> Tensor:
    """L_d: the PU objective (or the plain one with ``pu=False``); expectations over
    the last dimension (one loss per member of [K, B] inputs)."""
    if pu:
        return (eta * (-torch.log(d_e)).mean(-1) + (-torch.log(1.0 - d_o)).mean(-1)
                - eta * (-torch.log(1.0 - d_e)).mean(-1))
    return (-torch.log(d_e)).mean(-1) + (-torch.log(1.0 - d_o)).mean(-1)


def bc_weights(d_e: Tensor, d_o: Tensor, alpha: float, eta: float, form: str = "paper",
               zero_low_d: bool = False) -> tuple[Tensor, Tensor]:
    """The behaviour-cloning weights of D_e and D_o samples, from detached d."""
    d_e, d_o = d_e.detach(), d_o.detach()
    if zero_low_d:
        d_o = torch.where(d_o < 0.5, torch.zeros_like(d_o), d_o)
    if form == "paper":
        return alpha - eta / (d_e * (1.0 - d_e)), 1.0 / (1.0 - d_o)
    return alpha - 1.0 - eta / (d_e * (1.0 - d_e)), 1.0 / (1.0 - d_o) - 1.0


def unlabelled_d(d_o: Tensor, c: Config) -> Tensor:
    """D_o's d as the losses see it: clipped here when ``d_clip_on`` is ``unlabelled`` (the
    discriminator then leaves D_e's unclipped)."""
    return d_o.clamp(*c.d_clip) if c.d_clip_on == "unlabelled" else d_o


def policy_weights(d_e: Tensor, d_o: Tensor, c: Config) -> tuple[Tensor, Tensor]:
    """The weights the policy's loss takes: ``bc_weights`` under ``c``, then its unlabelled
    cap and labelled floor where set (``d_o`` from ``unlabelled_d``)."""
    w_e, w_o = bc_weights(d_e, d_o, c.alpha, c.eta, c.weights, c.zero_low_d)
    if c.unlabelled_weight_cap is not None:
        w_o = w_o.clamp(max=c.unlabelled_weight_cap)
    if c.labelled_weight_floor is not None:
        w_e = w_e.clamp(min=c.labelled_weight_floor)
    return w_e, w_o


def policy_loss(log_pi_e: Tensor, log_pi_o: Tensor, w_e: Tensor, w_o: Tensor) -> Tensor:
    """L_pi = E_{D_e}[-log pi . w_e] + E_{D_o}[-log pi . w_o] (log pi summed over dims;
    expectations over the last dimension)."""
    return (-log_pi_e * w_e).mean(-1) + (-log_pi_o * w_o).mean(-1)


def training_episodes(ids: np.ndarray, labels: Sequence[str], returns: np.ndarray, terminated: np.ndarray,
                      exclude_failed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Of episodes ``ids``, D_e's (labelled expert) and D_o's (the rest); under ``exclude_failed``
    without the failed ones of each (``learn.data.failed_episodes``, each set against its own median)."""
    expert = np.array([labels[i] == "expert" for i in ids], dtype=bool)
    sets = ids[expert], ids[~expert]
    if exclude_failed:
        sets = tuple(np.setdiff1d(s, failed_episodes(returns, terminated, s)) for s in sets)
    return sets


class DWBC(AlgorithmBase):
    name = "dwbc"
    Config = Config

    def __init__(self, dataset: Any, config: Config | dict | None = None, device: str | torch.device = "cpu",
                 seed: int = 0, seeds: Sequence[int] | None = None):
        super().__init__(dataset, config, device, seed, seeds)
        c, d = self.config, self.data
        labelled, unlabelled = training_episodes(d.episode_ids(), d.labels, d.returns, d.terminated, c.exclude_failed)
        self.expert_episodes = [int(i) for i in labelled]
        self.unlabelled_episodes = [int(i) for i in unlabelled]
        if not self.expert_episodes:
            raise ValueError("dwbc: the dataset has no episode labelled expert (D_e is empty)")
        if not self.unlabelled_episodes:
            raise ValueError("dwbc: every episode is labelled expert (D_o is empty); use bc")
        self.index_e = d.index(self.expert_episodes)
        self.index_o = d.index(self.unlabelled_episodes)
        self.policies = self._stack(lambda: TanhGaussianPolicy(d.obs_dim, d.act_dim, c.hidden, c.fixed_std,
                                                                  encoder=self.encoder), salt=1)
        clip = c.d_clip if c.d_clip_on == "both" else None  # else clipped on D_o in train_step
        self.discriminators = self._stack(lambda: Discriminator(d.obs_dim, d.act_dim, clip, c.logpi_per_dim,
                                                                c.logpi_normalize, self.encoder), salt=2)
        self.policy_optimizer = self._adam(self.policies, c.lr, c.betas, c.weight_decay)
        self.discriminator_optimizer = self._adam(self.discriminators, c.d_lr, c.betas)
        # Averaged weights are only exported: d keeps seeing the trained policy's log pi.
        self.policy_average = self._average(self.policies) if c.policy_average is not None else None

    def _stacks(self) -> dict[str, Stack]:
        return {"policy": self.policies, "discriminator": self.discriminators,
                **({"policy_average": self.policy_average} if self.policy_average is not None else {})}

    def _optimizers(self) -> dict[str, Adam]:
        return {"policy": self.policy_optimizer, "discriminator": self.discriminator_optimizer}

    @property
    def discriminator(self) -> nn.Module:
        return self.member_module("discriminator", 0)

    def train_step(self) -> dict[str, Tensor]:
        """One DWBC iteration of every seed: the discriminator (every
        ``d_update_every``-th) and the policy, on 256 + 256 fresh samples each.
        Tensors are [K, B, .], one row per seed; losses [K]."""
        c, B = self.config, self.config.batch_size
        s_e, a_e = self.data.sample_members([self.index_e] * self.size, B, self.generators)
        s_o, a_o = self.data.sample_members([self.index_o] * self.size, B, self.generators)
        # One policy pass for both sets: log pi per dimension, [K, 2B, act_dim].
        s, a = torch.cat([s_e, s_o], 1), torch.cat([a_e, a_o], 1)
        log_pi = self.policies.module.log_prob_per_dim(s, a)
        update_d = (self.state["step"] + 1) % c.d_update_every == 0  # code: total_it % 100 == 0, counted from 1
        with torch.set_grad_enabled(update_d):
            d = self.discriminators.module(s, a, log_pi)  # log pi enters detached
        d_e, d_o = d[:, :B], unlabelled_d(d[:, B:], c)
        losses: dict[str, Tensor] = {}
        if update_d:
            d_loss = discriminator_loss(d_e, d_o, c.eta, c.pu)
            if c.pu_divide_by_eta:
                d_loss = d_loss / c.eta
            self.discriminator_optimizer.zero_grad()
            d_loss.sum().backward()  # seeds are independent: the sum gives each its own gradient
            self.discriminator_optimizer.step()
            losses["discriminator"] = d_loss.detach()
        w_e, w_o = policy_weights(d_e, d_o, c)
        lp = log_pi.sum(-1)
        p_loss = policy_loss(lp[:, :B], lp[:, B:], w_e, w_o)
        self.policy_optimizer.zero_grad()
        p_loss.sum().backward()
        self.policy_optimizer.step()
        if self.policy_average is not None:
            self._update_average(self.policy_average, self.policies, c.policy_average)
        # The weights' means: how much of the policy's gradient the labelled set carries against
        # the unlabelled one (the code's expert weight falls to about 0.94 once d_e reaches the clip).
        losses.update({"policy": p_loss.detach(), "d_expert": d_e.detach().mean(-1),
                       "d_unlabelled": d_o.detach().mean(-1), "weight_expert": w_e.mean(-1),
                       "weight_unlabelled": w_o.mean(-1)})
        return losses

    def run(self, callback: Callable[[dict], None] | None = None, should_stop: Callable[[], bool] = lambda: False) -> dict:
        c, st = self.config, self.state  # every seed follows the same schedule
        t0 = time.perf_counter()
        last: dict[str, Tensor] = {}
        while st["step"] < c.steps:
            if should_stop():
                break
            losses = self.train_step()
            last.update(losses)
            for s in self.states:
                s["step"] += 1
            if st["step"] % c.log_every == 0 or st["step"] == c.steps:
                self._progress(callback, "dwbc", len(self.unlabelled_episodes), total_steps=c.steps, t0=t0, losses=last)
        if last:
            self._record_losses(last)
        for s in self.states:
            s["done"] = s["step"] >= c.steps
        self._add_elapsed(t0)
        return self._result([{**self.metrics(k), "expert_episodes": list(self.expert_episodes),
                              "unlabelled_episodes": len(self.unlabelled_episodes),
                              **{f"mean_d_{key}": v for key, v in self.episode_d(k).items()}}
                             for k in range(self.size)])

    # -- the discriminator as a tool -------------------------------------------
    @torch.no_grad()
    def d_values(self, index: Tensor, policy: nn.Module | None = None, normalizer: Any = None, k: int = 0) -> Tensor:
        """d(s, a, log pi(a|s)) on transitions ``index`` of the dataset, under seed
        k's discriminator, log pi from ``policy`` (default: seed k's; a candidate
        policy with its own ``normalizer`` sees the observations normalised its way)."""
        policy = self.member_policy(k) if policy is None else policy
        discriminator = self.member_module("discriminator", k)
        was = policy.training
        policy.eval()
        out = []
        chunk = self.data.chunk_size(1 << 30)
        vd = self.data.vector_dim
        for i in range(0, index.numel(), chunk):
            obs, act = self.data.obs[index[i:i + chunk]], self.data.act[index[i:i + chunk]]
            obs_pi = obs
            if normalizer is not None:  # back to raw observations, then the candidate's normalisation (the vector's)
                scale = torch.as_tensor(self.normalizer.std + self.normalizer.eps, dtype=obs.dtype, device=obs.device)
                raw = obs[..., :vd] * scale + torch.as_tensor(self.normalizer.mean, dtype=obs.dtype, device=obs.device)
                obs_pi = torch.cat([normalizer.normalize(raw), obs[..., vd:]], -1)
            out.append(discriminator(obs, act, policy.log_prob_per_dim(obs_pi, act)))
        policy.train(was)
        return torch.cat(out) if out else torch.zeros(0, device=self.device)

    def policy_score(self, policy: nn.Module | None = None, normalizer: Any = None) -> float:
        """The paper's offline policy selection: the mean of d over D_e with the
        candidate's log pi (higher: closer to the expert)."""
        return float(self.d_values(self.index_e, policy, normalizer).mean())

    def episode_d(self, k: int = 0) -> dict[str, float]:
        """Mean d over D_e and over D_o under seed k's trained policy (diagnostics)."""
        return {"expert": float(self.d_values(self.index_e, k=k).mean()),
                "unlabelled": float(self.d_values(self.index_o, k=k).mean())}
