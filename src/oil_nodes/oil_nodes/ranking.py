"""Offline policy ranking: which candidate to try on the robot first.

The DWBC seed's offline policy selection: a trained DWBC discriminator
d(s, a, log pi) scores a candidate policy by its mean over expert (s, a), with
the candidate's own log pi(a|s) as the third input (a policy that makes the
expert's actions likely looks expert to d). That d sees a candidate only
through log pi on expert pairs, the information expert NLL has, so two forms
that use more of it are computed beside it: d's logit before its clip, and d
on the candidate's own actions in every state of the dataset. Expert NLL,
action MSE and, optionally, fitted Q evaluation (``oil_nodes.fqe``) are the
criteria people use without a discriminator. Every criterion is "higher is
better".

Expert pairs that the judge or a candidate was trained on say little about
them, so ranking scores on held-out expert episodes: train everything with
``holdout`` (``train``, the trainer's ``holdout_episodes``) and the scorer
takes the judge's held-out episodes, refusing a candidate that saw them.

With closed-loop scores (the sim_bridge's normalized score, or in-process
evaluation, which the policy_server tests show to be the same), ``compare``
gives each criterion's Spearman and Kendall correlation with them and the
regret of trusting it: the best closed-loop score minus that of the
criterion's top pick.

``pick`` is rank's answer to "which checkpoint do I put on the robot?": one
candidate, by d on its own actions, or where FQE ran by the rank average of
the two (``RANK_AVERAGE``), and a confidence: the share of bootstrap
resamples of the dataset's episodes in which that candidate still comes first.

A candidate whose evaluation fails (``closed_loop``
raises ``EvaluationFailed``: the simulator died) keeps its offline scores,
says why under ``closed_loop_error``, ranks last in closed loop and is left
out of the correlations; the other candidates are evaluated as usual.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy import stats

from oil_nodes.checkpoint import Checkpoint, CheckpointError
from oil_nodes.dataset import Dataset
from oil_nodes.fqe import fqe_start_values
from oil_nodes.learn.dwbc import Discriminator
from oil_nodes.learn.vision import flat_observation
from oil_nodes.train import resumable_path, seed_output, train

# Every criterion is "higher is better". The seed's form first: mean clipped d on the held-out
# expert (s, a) with the candidate's log pi.
CRITERIA = ("dwbc_discriminator", "dwbc_logit", "dwbc_own_actions", "expert_nll", "action_mse")
FQE_CRITERION = "fqe"
# What rank sorts by without closed-loop scores: at scale (benchmarks/results/ranking.md, held-out
# experts) it predicted the closed loop best of the criteria, at no cost beyond the judge.
DEFAULT_CRITERION = "dwbc_own_actions"
# Where FQE ran, rank ranks by the mean of a candidate's ranks under the two. Over the four locomotion
# corpora of benchmarks/results/ranking.json it raised the mean Spearman from 0.69 to 0.70 and cut the
# mean top-pick regret from 23.6 to 14.1 normalized points (ant 55 -> 37, halfcheetah 37 -> 17; hopper the
# same, walker2d 0 -> 0.6); FQE alone did worse than d on own actions on halfcheetah (0.19 against 0.55).
RANK_AVERAGE = "rank_average"
COMBINED = (DEFAULT_CRITERION, FQE_CRITERION)
PICK_DRAWS = 1000  # bootstrap resamples behind a pick's confidence
OWN_ACTION_STATES = 20_000  # dataset states d judges a candidate's own actions in (an even subsample)
# Camera tasks: fewer such states, and the networks run CAMERA_BATCH rows at a time (a conv encoder
# over 20k frames at once would take gigabytes).
CAMERA_OWN_ACTION_STATES, CAMERA_BATCH = 2_000, 256


class RankingError(ValueError):
    """A judge without a discriminator, a dataset without expert labels, specs that differ,
    or a candidate trained on the episodes held out to rank it."""


def expert_episodes(dataset: Dataset, holdout: Sequence[int] = ()) -> list[int]:
    """The episodes ranking scores on: the held-out ones (each must be labelled expert), or with
    none held out, every expert-labelled episode."""
    labels = dataset.labels()
    if holdout:
        bad = [i for i in holdout if not 0 <= i < len(labels) or labels[i] != "expert"]
        if bad:
            raise RankingError(f"dataset {dataset.path}: held-out episodes {bad} are not expert-labelled episodes "
                               f"of it; hold out expert episodes (those labelled expert: "
                               f"{[i for i, label in enumerate(labels) if label == 'expert']})")
        return sorted(int(i) for i in holdout)
    chosen = [i for i, label in enumerate(labels) if label == "expert"]
    if not chosen:
        raise RankingError(f"dataset {dataset.path}: no episode is labelled expert; ranking scores candidates on "
                           f"expert-labelled transitions")
    return chosen


def rows_of(dataset: Dataset, episodes: Sequence[int]) -> np.ndarray:
    return np.concatenate([np.arange(dataset.episodes[i].start, dataset.episodes[i].stop) for i in episodes])


def _check_spec(what: str, checkpoint: Checkpoint, dataset: Dataset) -> None:
    diffs = dataset.spec.differences(checkpoint.spec)
    if diffs:
        raise RankingError(f"{what} {checkpoint.path} does not fit dataset {dataset.path}: " + "; ".join(diffs))


@dataclass
class EpisodeValues:
    """A criterion as a sum over the dataset's episodes: its value is totals.sum() / counts.sum(),
    and a resample of the episodes weights both alike."""

    totals: np.ndarray  # [episodes]
    counts: np.ndarray  # [episodes]: how many of the criterion's samples each episode holds


class OfflineScorer:
    """Scores candidates on a dataset's held-out expert episodes (``holdout``; default: those
    the judge's training left out; with none, every expert-labelled one); the judge is a DWBC
    checkpoint. Criteria (``CRITERIA``):

    * ``dwbc_discriminator``: the seed's form, the mean of d (clipped to the judge's [0.1, 0.9])
      over the held-out expert (s, a), with the candidate's log pi(a|s) as d's third input;
    * ``dwbc_logit``: the same before the sigmoid and the clip, log(d / (1 - d)), so that
      candidates that all fit the expert data do not tie at the clip;
    * ``dwbc_own_actions``: the mean logit of d on the candidate's own deterministic action
      pi(s), and its log pi there, in every dataset state (an even subsample, D_o included):
      does it act like the expert where the data is not expert?
    * ``expert_nll``: the mean log-likelihood of the held-out expert actions (i.e. -NLL);
    * ``action_mse``: minus the mean squared error of its deterministic action on them.
    """

    def __init__(self, judge: Checkpoint, dataset: Dataset, holdout: Sequence[int] | None = None):
        tensors = judge.discriminator_tensors()
        if not tensors or "discriminator_config" not in judge.meta:
            raise RankingError(f"judge {judge.path}: no discriminator (algorithm {judge.algorithm}); "
                               f"train one with algorithm dwbc")
        _check_spec("judge", judge, dataset)
        self.judge, self.dataset = judge, dataset
        self.holdout = sorted(int(i) for i in (judge.holdout_episodes if holdout is None else holdout))
        self.discriminator = Discriminator(**judge.meta["discriminator_config"])
        try:
            self.discriminator.load_state_dict(tensors)
        except RuntimeError as exc:
            raise CheckpointError(f"checkpoint {judge.path}: discriminator weights do not fit: {exc}") from None
        self.discriminator.eval()
        self.episodes = expert_episodes(dataset, self.holdout)
        self._check_unseen("judge", judge)
        rows = rows_of(dataset, self.episodes)
        self.obs = np.asarray(dataset.observations[rows], dtype=np.float64)
        self.act = np.asarray(dataset.actions[rows], dtype=np.float64)
        cameras = dataset.spec.cameras
        n_states = min(len(dataset), CAMERA_OWN_ACTION_STATES if cameras else OWN_ACTION_STATES)
        every = np.linspace(0, len(dataset) - 1, n_states).astype(np.int64)
        self.states = np.asarray(dataset.observations[every], dtype=np.float64)
        # The episode of each of those states, so that a pick's confidence can resample episodes.
        starts = np.array([e.start for e in dataset.episodes])
        self.state_episodes = np.searchsorted(starts, every, side="right") - 1
        self.state_counts = np.bincount(self.state_episodes, minlength=len(starts)).astype(np.float64)
        # Camera tasks: the frames of those rows, read from the memory-mapped store once.
        self.obs_frames = {c.name: np.asarray(dataset.frames(c.name)[rows]) for c in cameras}
        self.state_frames = {c.name: np.asarray(dataset.frames(c.name)[every]) for c in cameras}
        self._judge_act = self._tensor(judge.scaler.to_unit(self.act, self.obs))

    def _batches(self, obs: np.ndarray, frames: dict[str, np.ndarray]):
        """(rows, {camera: their frames}): all rows at once, or CAMERA_BATCH at a time with cameras."""
        size = CAMERA_BATCH if frames else max(len(obs), 1)
        for i in range(0, len(obs), size):
            rows = slice(i, i + size)
            yield rows, {name: f[rows] for name, f in frames.items()}

    def _judge_input(self, obs: np.ndarray, frames: dict[str, np.ndarray]) -> torch.Tensor:
        """d's observation input: the judge's normalised vector, and the pixels its own encoder reads."""
        vector = self._tensor(self.judge.normalizer.normalize(obs))
        encoder = self.discriminator.encoder
        return flat_observation(vector, frames, encoder.config) if encoder is not None else vector

    def _check_unseen(self, what: str, checkpoint: Checkpoint) -> None:
        seen = sorted(set(self.holdout) - set(checkpoint.holdout_episodes))
        if seen:
            raise RankingError(f"{what} {checkpoint.path} was trained on episodes {seen}, which are held out to "
                               f"rank on; train it with holdout_episodes {self.holdout}")

    @staticmethod
    def _tensor(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32)

    def scores(self, candidate: Checkpoint) -> dict[str, float]:
        return self.scores_by_episode(candidate)[0]

    @torch.no_grad()
    def scores_by_episode(self, candidate: Checkpoint) -> tuple[dict[str, float], dict[str, EpisodeValues]]:
        """The criteria, and d on own actions per dataset episode (for ``pick``'s resampling)."""
        _check_spec("candidate", candidate, self.dataset)
        self._check_unseen("candidate", candidate)
        policy = candidate.policy
        unit = lambda scaler, action, obs: self._tensor(scaler.to_unit(action, obs))  # noqa: E731
        log_pi, d, d_logit, error, own_d = [], [], [], [], []
        for rows, frames in self._batches(self.obs, self.obs_frames):
            lp = policy.log_prob_per_dim(candidate.normalized(self.obs[rows], frames),
                                         unit(candidate.scaler, self.act[rows], self.obs[rows]).to(candidate.device)).cpu()
            d_args = (self._judge_input(self.obs[rows], frames), self._judge_act[rows], lp)
            log_pi.append(lp)
            d.append(self.discriminator(*d_args))
            d_logit.append(self.discriminator.logit(*d_args))
            error.append(candidate.act_batch(self.obs[rows], frames) - self.act[rows])
        for rows, frames in self._batches(self.states, self.state_frames):
            own_action = candidate.act_batch(self.states[rows], frames)  # spec units
            own_log_pi = policy.log_prob_per_dim(candidate.normalized(self.states[rows], frames),
                                                 unit(candidate.scaler, own_action, self.states[rows]).to(candidate.device)).cpu()
            own_d.append(self.discriminator.logit(self._judge_input(self.states[rows], frames),
                                                  unit(self.judge.scaler, own_action, self.states[rows]), own_log_pi))
        log_pi, error, own_d = torch.cat(log_pi), np.concatenate(error), torch.cat(own_d).double().numpy()
        own_totals = np.bincount(self.state_episodes, weights=own_d, minlength=len(self.state_counts))
        return ({"dwbc_discriminator": float(torch.cat(d).mean()),
                 "dwbc_logit": float(torch.cat(d_logit).mean()),
                 "dwbc_own_actions": float(own_d.mean()),
                 "expert_nll": float(log_pi.sum(-1).mean()),  # mean log-likelihood, i.e. -NLL
                 "action_mse": -float((error ** 2).sum(-1).mean())},
                {DEFAULT_CRITERION: EpisodeValues(own_totals, self.state_counts)})


class EvaluationFailed(RuntimeError):
    """One candidate's closed-loop evaluation failed (sim_bridge died, stopped answering);
    ``rank`` records it against that candidate and goes on with the others."""


@dataclass
class Candidate:
    name: str
    checkpoint: str
    offline: dict[str, float] = field(default_factory=dict)
    closed_loop: float = math.nan
    closed_loop_error: str = ""  # why its closed-loop evaluation failed (closed_loop is then NaN)
    by_episode: dict[str, EpisodeValues] = field(default_factory=dict, repr=False)  # for pick's confidence


def rank_order(values: Sequence[float]) -> list[int]:
    """1 = highest."""
    order = np.argsort(-np.asarray(values, dtype=np.float64), kind="stable")
    ranks = np.empty(len(values), dtype=int)
    ranks[order] = np.arange(1, len(values) + 1)
    return ranks.tolist()


def criteria_of(candidates: Sequence[Candidate]) -> list[str]:
    """The criteria the candidates were scored by, in ``CRITERIA`` order (FQE and the rank average last,
    where FQE ran)."""
    return [k for k in CRITERIA + (FQE_CRITERION, RANK_AVERAGE) if candidates and k in candidates[0].offline]


def ranking_criterion(candidates: Sequence[Candidate]) -> str:
    """What rank ranks by: the rank average where FQE ran, else d on own actions."""
    return RANK_AVERAGE if candidates and RANK_AVERAGE in candidates[0].offline else DEFAULT_CRITERION


def _rank_average(values: np.ndarray) -> np.ndarray:
    """[criteria, ..., K] values -> [..., K]: the mean rank, 1 the lowest (higher is better, as for every
    criterion), ties broken by the first criterion. Mean ranks step by halves, so a fraction of a step
    orders the ties and nothing else."""
    ranks = stats.rankdata(values, axis=-1)
    return ranks.mean(0) + ranks[0] / (4 * (values.shape[-1] + 1))


def add_rank_average(candidates: Sequence[Candidate]) -> None:
    """Each candidate's ``RANK_AVERAGE`` over ``COMBINED`` (both must be there)."""
    average = _rank_average(np.array([[c.offline[k] for c in candidates] for k in COMBINED]))
    for c, value in zip(candidates, average):
        c.offline[RANK_AVERAGE] = float(value)


@dataclass
class Pick:
    """rank's answer: the candidate to put on the robot first, by ``criterion``; ``confidence`` is the
    share of ``draws`` bootstrap resamples of the dataset's episodes in which it still comes first, and
    ``contenders`` the others that come first in some, with their shares. It covers which episodes the
    log happens to hold, not the training noise of the judge or of FQE's networks."""

    name: str
    checkpoint: str
    criterion: str
    confidence: float
    contenders: dict[str, float]
    draws: int

    def describe(self) -> str:
        others = ", ".join(f"{name} {share:.0%}" for name, share in self.contenders.items())
        return (f"pick: {self.name} ({self.checkpoint}), by {HEADINGS[self.criterion]}; confidence "
                f"{self.confidence:.0%} of {self.draws} resamples" + (f"; also first: {others}" if others else ""))


def pick(candidates: Sequence[Candidate], draws: int = PICK_DRAWS, seed: int = 0) -> Pick:
    """The top candidate by ``ranking_criterion`` and its confidence (``Pick``). Every candidate needs
    ``by_episode`` for the criteria it combines (``rank`` fills it)."""
    if not candidates:
        raise RankingError("no candidates to pick from")
    criterion = ranking_criterion(candidates)
    parts = COMBINED if criterion == RANK_AVERAGE else (criterion,)
    best = int(np.argmax([c.offline[criterion] for c in candidates]))
    missing = [c.name for c in candidates if any(k not in c.by_episode for k in parts)]
    if missing:
        raise RankingError(f"candidates {missing}: no per-episode scores to resample (score them with rank)")
    n_episodes = len(candidates[0].by_episode[parts[0]].counts)
    weights = np.random.default_rng(seed).multinomial(n_episodes, np.full(n_episodes, 1 / n_episodes), size=draws)
    resampled = []
    for k in parts:
        totals = np.stack([c.by_episode[k].totals for c in candidates])  # [K, episodes]
        counts = weights @ candidates[0].by_episode[k].counts  # [draws]
        full = np.array([c.offline[k] for c in candidates])
        # A draw without any of the criterion's samples keeps the full data's value.
        resampled.append(np.where(counts[:, None] > 0, weights @ totals.T / np.maximum(counts, 1e-12)[:, None], full))
    values = _rank_average(np.stack(resampled)) if criterion == RANK_AVERAGE else resampled[0]
    shares = np.bincount(np.argmax(values, axis=1), minlength=len(candidates)) / draws
    contenders = {candidates[i].name: float(shares[i]) for i in np.argsort(-shares, kind="stable")
                  if i != best and shares[i] > 0}
    return Pick(candidates[best].name, candidates[best].checkpoint, criterion, float(shares[best]), contenders, draws)


def compare(candidates: Sequence[Candidate]) -> dict[str, dict[str, float]]:
    """Per criterion: Spearman and Kendall against the closed-loop scores, and the regret of its top pick
    (over the candidates whose evaluation did not fail)."""
    candidates = [c for c in candidates if not c.closed_loop_error]
    closed = np.array([c.closed_loop for c in candidates])
    out = {}
    for criterion in criteria_of(candidates):
        offline = np.array([c.offline[criterion] for c in candidates])
        spearman = stats.spearmanr(offline, closed).statistic
        kendall = stats.kendalltau(offline, closed).statistic
        out[criterion] = {"spearman": float(spearman), "kendall": float(kendall),
                          "regret": float(closed.max() - closed[int(np.argmax(offline))]),
                          "top_pick": candidates[int(np.argmax(offline))].name}
    return out


HEADINGS = {"dwbc_discriminator": "discriminator", "dwbc_logit": "d logit", "dwbc_own_actions": "d on own actions",
            "expert_nll": "expert log-lik", "action_mse": "-action MSE", "fqe": "FQE",
            "rank_average": "rank average (d on own actions, FQE)"}


def table(candidates: Sequence[Candidate]) -> str:
    """Markdown: each candidate's scores and ranks, best closed-loop first (best by
    ``ranking_criterion`` first where there are no closed-loop scores)."""
    criteria = criteria_of(candidates)
    ranks = {k: rank_order([c.offline[k] for c in candidates]) for k in criteria}
    evaluated = not any(math.isnan(c.closed_loop) and not c.closed_loop_error for c in candidates)
    # A failed evaluation ranks last (NaN would sort anywhere).
    closed_rank = (rank_order([-math.inf if c.closed_loop_error else c.closed_loop for c in candidates])
                   if evaluated else ranks[ranking_criterion(candidates)])
    lines = ["| candidate | closed loop (rank) | " + " | ".join(f"{HEADINGS[k]} (rank)" for k in criteria) + " |",
             "|---|---|" + "---|" * len(criteria)]
    for i in sorted(range(len(candidates)), key=lambda i: closed_rank[i]):
        c = candidates[i]
        closed = ("evaluation failed" if c.closed_loop_error else f"{c.closed_loop:.1f} ({closed_rank[i]})") \
            if evaluated else "not evaluated"
        lines.append(f"| {c.name} | {closed} | " + " | ".join(f"{c.offline[k]:.4g} ({ranks[k][i]})" for k in criteria)
                     + " |")
    return "\n".join(lines)


def criteria_table(criteria: dict[str, dict]) -> str:
    """Markdown: compare()'s figures, one row per criterion."""
    return "\n".join(["| criterion | Spearman | Kendall | regret | top pick |", "|---|---|---|---|---|"] + [
        f"| {k} | {v['spearman']:.3f} | {v['kendall']:.3f} | {v['regret']:.1f} | {v['top_pick']} |"
        for k, v in criteria.items()])


def rank(dataset: str | Path, judge: str | Path, checkpoints: Sequence[str | Path],
         closed_loop: Callable[[Candidate], float] | None = None,
         progress: Callable[[int, Candidate], None] | None = None, holdout: Sequence[int] | None = None,
         fqe_steps: int = 0, names: Sequence[str] | None = None,
         fqe_progress: Callable[[int, int], None] | None = None,
         backend=None) -> tuple[list[Candidate], dict | None, list[int]]:
    """Score each checkpoint offline (on the held-out expert episodes: ``holdout``, default the
    judge's; with ``fqe_steps``, by FQE and the rank average too), and with ``closed_loop`` in closed
    loop; returns the candidates (named ``names``, default the files' stems; ``pick`` picks from
    them), ``compare``'s figures where evaluated, and the episodes it scored on. ``backend``
    (``oil_nodes.compute``) scores the candidates offline there, one scorer per worker (the judge
    and the dataset loaded once each)."""
    scorer = OfflineScorer(Checkpoint.load(judge), Dataset.load(dataset), holdout)
    loaded = [Checkpoint.load(path) for path in checkpoints]
    names = [Path(path).stem for path in checkpoints] if names is None else list(names)
    if backend is None:
        offline = [scorer.scores_by_episode(ck) for ck in loaded]
    else:
        offline = backend.map_with(_scorer, (str(judge), str(dataset), holdout), _offline_scores,
                                   [str(path) for path in checkpoints])
    candidates = [Candidate(name, str(path), scores, by_episode=by_episode)
                  for name, path, (scores, by_episode) in zip(names, checkpoints, offline)]
    if fqe_steps > 0:
        values = fqe_start_values(scorer.dataset, loaded, steps=fqe_steps, progress=fqe_progress)  # [K, starts]
        episodes = scorer.dataset.episodes
        started = np.array([i for i, e in enumerate(episodes) if e.length > 0])
        counts = np.zeros(len(episodes))
        counts[started] = 1.0
        for c, starts in zip(candidates, values):
            c.offline[FQE_CRITERION] = float(starts.mean())
            totals = np.zeros(len(episodes))
            totals[started] = starts
            c.by_episode[FQE_CRITERION] = EpisodeValues(totals, counts)
        add_rank_average(candidates)
    for i, c in enumerate(candidates, start=1):
        if closed_loop is not None:
            try:
                c.closed_loop = float(closed_loop(c))
            except EvaluationFailed as exc:  # that candidate's, not the ranking's: the others go on
                c.closed_loop_error = str(exc)
        if progress is not None:
            progress(i, c)
    evaluated = sum(not c.closed_loop_error for c in candidates)
    return candidates, compare(candidates) if closed_loop is not None and evaluated > 1 else None, scorer.episodes


def _scorer(judge: str, dataset: str, holdout: Sequence[int] | None) -> OfflineScorer:
    return OfflineScorer(Checkpoint.load(judge), Dataset.load(dataset), holdout)


def _offline_scores(scorer: OfflineScorer, checkpoint: str) -> tuple[dict[str, float], dict[str, EpisodeValues]]:
    return scorer.scores_by_episode(Checkpoint.load(checkpoint))


def train_snapshots(dataset: str | Path, algorithm: str, output: str | Path, config: dict, seeds: int | Sequence[int],
                    take: Callable[[dict, dict | None], bool], name: str,
                    progress: Callable[[dict], None] | None = None,
                    snapshot_seeds: Sequence[int] | None = None,
                    holdout: Sequence[int] = ()) -> list[tuple[str, str]]:
    """Train once (several seeds: one batched run), keeping the policy wherever
    ``take(progress, previous)`` says (a COIL stage ending, a DWBC step count);
    returns [(label, checkpoint)] seed by seed, each seed's final checkpoint
    after its snapshots. ``name`` may hold ``{seed}``; snapshots are kept of
    ``snapshot_seeds`` (default: every seed).

    A snapshot is the resumable checkpoint of a run stopped there (it holds the
    policy of that moment), and the run resumes from it; a resumed run ends as
    an uninterrupted one would, so the final policy is the usual one."""
    seeds = [seeds] if isinstance(seeds, int) else [int(s) for s in seeds]
    keep = set(seeds if snapshot_seeds is None else snapshot_seeds)
    output = Path(output)
    snaps: dict[int, list[tuple[str, str]]] = {s: [] for s in seeds}
    state: dict = {"previous": None, "stop": False, "at": None}

    def on_progress(p: dict) -> None:
        if progress is not None:
            progress(p)
        if take(p, state["previous"]):
            state["stop"], state["at"] = True, p
        state["previous"] = p

    resume = None
    while True:
        state["stop"] = False
        result = train(dataset, algorithm, output, config, seeds=seeds, resume=resume, progress=on_progress,
                       should_stop=lambda: state["stop"], holdout=holdout)
        if result["finished"]:
            return [item for s, path in zip(seeds, result["checkpoints"])
                    for item in snaps[s] + [(f"{name.format(seed=s)} final", path)]]
        at = state["at"]
        for s, path in zip(seeds, result["checkpoints"]):
            if s not in keep:
                continue
            label = f"{name.format(seed=s)} step {at['step']}" + (f" ({at['stage']})" if "stage " in at.get("stage", "")
                                                                  else "")
            final = seed_output(output, s, seeds)
            snapshot = final.with_name(f"{final.stem}.step{at['step']}{final.suffix}")
            shutil.copyfile(path, snapshot)
            snaps[s].append((label, str(snapshot)))
        resume = [resumable_path(seed_output(output, s, seeds)) for s in seeds]


# The candidates a user ends up with: BC variants, COIL stages, DWBC at several
# training steps, several seeds. Budgets in gradient steps.
FULL_BUDGET = {"bc_steps": 10_000, "dwbc_steps": 10_000, "coil": {}, "coil_snapshot_every": 8, "bcnd": {}}
QUICK_BUDGET = {"bc_steps": 300, "dwbc_steps": 300,
                "coil": {"loops_per_trajectory": 5, "num_trajectories": 6, "pretrain_steps": 50},
                "coil_snapshot_every": 2, "bcnd": {"members": 2, "iterations": 2, "steps_per_iteration": 100}}


@dataclass
class TrainingRun:
    """One run of the candidate set: ``seeds`` trained together, snapshots of
    ``snapshot_seeds`` where ``take`` (a rule, as data: it goes to a worker
    process) says: {"steps": [..]} or {"coil_stage_every": n}."""

    name: str  # with {seed}
    algorithm: str
    config: dict
    seeds: list[int]
    take: dict = field(default_factory=dict)
    snapshot_seeds: list[int] = field(default_factory=list)
    holdout: list[int] = field(default_factory=list)  # episodes no run trains on


def _take(rule: dict, p: dict, previous: dict | None) -> bool:
    if "steps" in rule:
        return p["step"] in rule["steps"]
    if "coil_stage_every" in rule:
        return p["stage"].endswith(" done") and p.get("curriculum_stage", 0) % rule["coil_stage_every"] == 0
    return False


def candidate_runs(budget: dict = FULL_BUDGET) -> list[TrainingRun]:
    """The candidate set's runs, in the order the candidates are listed (the judge first).
    ``budget["seeds"]`` (default [0, 1]) are the seeds of DWBC, BC-all and BC-expert; the
    others take the first. Snapshots along training are kept of the first seed (of every seed
    with ``budget["snapshot_every_seed"]``); ``budget["bc_expert_snapshot"]`` adds BC-expert at
    a tenth of its steps."""
    n_bc, n_dwbc = budget["bc_steps"], budget["dwbc_steps"]
    seeds = list(budget.get("seeds", [0, 1]))
    first = seeds[:1]
    snap = seeds if budget.get("snapshot_every_seed") else first
    return [
        TrainingRun("DWBC seed {seed}", "dwbc", {"steps": n_dwbc, "log_every": max(1, n_dwbc // 10)}, seeds,
                    {"steps": [n_dwbc // 5, n_dwbc // 2]}, snap),
        TrainingRun("BC-all seed {seed}", "bc", {"steps": n_bc, "log_every": max(1, n_bc // 10)}, seeds,
                    {"steps": [n_bc // 10]}, snap),
        TrainingRun("BC-expert seed {seed}", "bc_expert", {"steps": n_bc}, seeds,
                    {"steps": [n_bc // 10]} if budget.get("bc_expert_snapshot") else {}, snap),
        TrainingRun("BC-top10% seed {seed}", "bc_topk", {"steps": n_bc, "top_percent": 10.0}, first),
        TrainingRun("COIL seed {seed}", "coil", budget["coil"], first, {"coil_stage_every": budget["coil_snapshot_every"]},
                    first),
        TrainingRun("BCND seed {seed}", "bcnd", budget["bcnd"], first),
    ]


def _train_run(run: TrainingRun, dataset: str, work: str, messages: Any = None) -> tuple[list[tuple[str, str]], dict]:
    """One TrainingRun (in this process or a worker): [(label, checkpoint)] and each final's progress history."""
    history: list[dict] = []
    label = run.name.format(seed=",".join(map(str, run.seeds)))
    t0 = last = time.monotonic()

    def report(text: str) -> None:
        if messages is not None:
            messages.put(text)

    def progress(p: dict) -> None:
        nonlocal last
        history.append(p)
        if time.monotonic() - last >= 10.0:  # a sign of life on long runs
            last = time.monotonic()
            total = f"/{p['total_steps']}" if p["total_steps"] else ""
            report(f"  {label}: step {p['step']}{total}, {p['stage']}")

    report(f"training {label} ...")
    stem = run.name.replace(" ", "_").replace("{seed}", "{seed}")
    taken = train_snapshots(dataset, run.algorithm, Path(work) / f"{stem}.safetensors", run.config, run.seeds,
                            lambda p, prev: _take(run.take, p, prev), run.name, progress, run.snapshot_seeds,
                            run.holdout)
    report(f"  {label}: {history[-1]['step'] if history else 0} steps in {time.monotonic() - t0:.0f} s, "
           f"{len(taken)} checkpoint(s)")
    curves = {}
    for s in run.seeds:  # the batch's progress follows its first seed
        curves[f"{run.name.format(seed=s)} final"] = history if s == run.seeds[0] else []
    return taken, curves


def train_candidates(dataset: str | Path, work: str | Path, budget: dict = FULL_BUDGET,
                     report: Callable[[str], None] = print,
                     curves: dict[str, list[dict]] | None = None,
                     workers: int | None = None, holdout: Sequence[int] = (),
                     backend=None) -> tuple[list[Candidate], str]:
    """Train the candidate set on ``dataset``; returns (candidates, the judge: DWBC seed 0's final checkpoint).
    ``curves`` (if given) collects each final run's progress, by candidate name (the first seed of a
    batched run). The runs (seeds of one algorithm batched together) go to ``workers`` processes (default:
    one per core, at most 2; 1: in this process), and the candidates come out in the same order whatever
    finishes first. No run trains on the episodes ``holdout`` (kept back to rank on). A Ray
    ``backend`` (``oil_nodes.compute``) runs them on its cluster instead (each run reported as it
    ends)."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    runs = candidate_runs(budget)
    for r in runs:
        r.holdout = [int(i) for i in holdout]
    workers = min(2, os.cpu_count() or 1) if workers is None else int(workers)
    if backend is not None and backend.name != "local":
        order = sorted(range(len(runs)), key=lambda i: -_cost(runs[i]))  # longest first, as below
        tasks = {backend.submit(_train_run, runs[i], str(dataset), str(work)): i for i in order}
        by_run = {}
        for task in backend.as_completed(list(tasks)):
            i = tasks[task]
            by_run[i] = backend.result(task)
            report(f"  {runs[i].name.format(seed=','.join(map(str, runs[i].seeds)))}: {len(by_run[i][0])} "
                   f"checkpoint(s) ({len(by_run)}/{len(runs)} runs)")
        results = [by_run[i] for i in range(len(runs))]
    elif workers <= 1:
        class Direct:
            @staticmethod
            def put(text: str) -> None:
                report(text)
        results = [_train_run(r, str(dataset), str(work), Direct) for r in runs]
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Manager() as manager, ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            messages = manager.Queue()
            # Longest first, so that the last to start is a short one.
            order = sorted(range(len(runs)), key=lambda i: -_cost(runs[i]))
            futures = {i: pool.submit(_train_run, runs[i], str(dataset), str(work), messages) for i in order}
            pending = set(futures.values())
            while pending:
                done, pending = wait(pending, timeout=0.2)
                while not messages.empty():
                    report(messages.get())
                for f in done:
                    f.result()  # a failed run fails here
            while not messages.empty():
                report(messages.get())
            results = [futures[i].result() for i in range(len(runs))]
    made = [item for taken, _ in results for item in taken]
    if curves is not None:
        for _, c in results:
            curves.update(c)
    judge = next(path for label, path in made if label == "DWBC seed 0 final")
    return [Candidate(name, path) for name, path in made], judge


def _cost(run: TrainingRun) -> float:
    """A rough size of a run, for scheduling: seed-steps of a 2 x 256 policy on 256 samples (DWBC's
    step counted 2.5 times, a BCND step once per member; COIL by its pre-training and 30 stages)."""
    c = run.config
    if run.algorithm == "bcnd":
        from oil_nodes.learn.bcnd import Config as BCNDConfig

        b = BCNDConfig.from_dict(c)
        steps = b.iterations * b.steps_per_iteration * b.members
    elif run.algorithm == "coil":
        from oil_nodes.learn.coil import Config as COILConfig

        k = COILConfig.from_dict(c)
        steps = k.pretrain_steps + 30 * k.loops_per_trajectory
    else:
        steps = c.get("steps", 10_000) * (2.5 if run.algorithm == "dwbc" else 1.0)
    return steps * len(run.seeds)
