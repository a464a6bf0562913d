"""Offline policy ranking: which candidate to try on the robot first.

The DWBC seed's offline policy selection: a trained DWBC discriminator
d(s, a, log pi) scores a candidate policy by its mean over the expert-labelled
(s, a) of a dataset, with the candidate's own log pi(a|s) as the third input
(a policy that makes the expert's actions likely looks expert to d). Two
criteria people use without a discriminator are computed beside it on the
same transitions: the expert data's log-likelihood under the candidate
(negative NLL) and the negative mean squared error of its deterministic
action. Every criterion is "higher is better".

With closed-loop scores (the sim_bridge's normalized score, or in-process
evaluation, which the policy_server tests show to be the same), ``compare``
gives each criterion's Spearman and Kendall correlation with them and the
regret of trusting it: the best closed-loop score minus that of the
criterion's top pick.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from scipy import stats

from oil_nodes.checkpoint import Checkpoint, CheckpointError
from oil_nodes.dataset import Dataset
from oil_nodes.learn.dwbc import Discriminator
from oil_nodes.train import resumable_path, seed_output, train

CRITERIA = ("dwbc_discriminator", "expert_nll", "action_mse")


class RankingError(ValueError):
    """A judge without a discriminator, a dataset without expert labels, or specs that differ."""


def expert_transitions(dataset: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """Observations and actions (spec units) of the episodes labelled expert."""
    rows = [np.arange(e.start, e.stop) for e in dataset.episodes if e.label == "expert"]
    if not rows:
        raise RankingError(f"dataset {dataset.path}: no episode is labelled expert; ranking scores candidates on "
                           f"expert-labelled transitions")
    index = np.concatenate(rows)
    return np.asarray(dataset.observations[index], dtype=np.float64), np.asarray(dataset.actions[index],
                                                                                  dtype=np.float64)


def _check_spec(what: str, checkpoint: Checkpoint, dataset: Dataset) -> None:
    diffs = dataset.spec.differences(checkpoint.spec)
    if diffs:
        raise RankingError(f"{what} {checkpoint.path} does not fit dataset {dataset.path}: " + "; ".join(diffs))


class OfflineScorer:
    """Scores candidates on a dataset's expert transitions; the judge is a DWBC checkpoint."""

    def __init__(self, judge: Checkpoint, dataset: Dataset):
        tensors = judge.discriminator_tensors()
        if not tensors or "discriminator_config" not in judge.meta:
            raise RankingError(f"judge {judge.path}: no discriminator (algorithm {judge.algorithm}); "
                               f"train one with algorithm dwbc")
        _check_spec("judge", judge, dataset)
        self.judge, self.dataset = judge, dataset
        self.discriminator = Discriminator(**judge.meta["discriminator_config"])
        try:
            self.discriminator.load_state_dict(tensors)
        except RuntimeError as exc:
            raise CheckpointError(f"checkpoint {judge.path}: discriminator weights do not fit: {exc}") from None
        self.discriminator.eval()
        self.obs, self.act = expert_transitions(dataset)
        self._judge_obs = self._tensor(judge.normalizer.normalize(self.obs))
        self._judge_act = self._tensor(judge.scaler.to_unit(self.act))

    @staticmethod
    def _tensor(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32)

    @torch.no_grad()
    def scores(self, candidate: Checkpoint) -> dict[str, float]:
        _check_spec("candidate", candidate, self.dataset)
        policy = candidate.policy.cpu()
        obs_n = self._tensor(candidate.normalizer.normalize(self.obs))
        act_unit = self._tensor(candidate.scaler.to_unit(self.act))
        log_pi = policy.log_prob_per_dim(obs_n, act_unit)
        d = self.discriminator(self._judge_obs, self._judge_act, log_pi)
        error = candidate.act_batch(self.obs) - self.act
        return {"dwbc_discriminator": float(d.mean()),
                "expert_nll": float(log_pi.sum(-1).mean()),  # mean log-likelihood, i.e. -NLL
                "action_mse": -float((error ** 2).sum(-1).mean())}


@dataclass
class Candidate:
    name: str
    checkpoint: str
    offline: dict[str, float] = field(default_factory=dict)
    closed_loop: float = math.nan


def rank_order(values: Sequence[float]) -> list[int]:
    """1 = highest."""
    order = np.argsort(-np.asarray(values, dtype=np.float64), kind="stable")
    ranks = np.empty(len(values), dtype=int)
    ranks[order] = np.arange(1, len(values) + 1)
    return ranks.tolist()


def compare(candidates: Sequence[Candidate]) -> dict[str, dict[str, float]]:
    """Per criterion: Spearman and Kendall against the closed-loop scores, and the regret of its top pick."""
    closed = np.array([c.closed_loop for c in candidates])
    out = {}
    for criterion in CRITERIA:
        offline = np.array([c.offline[criterion] for c in candidates])
        spearman = stats.spearmanr(offline, closed).statistic
        kendall = stats.kendalltau(offline, closed).statistic
        out[criterion] = {"spearman": float(spearman), "kendall": float(kendall),
                          "regret": float(closed.max() - closed[int(np.argmax(offline))]),
                          "top_pick": candidates[int(np.argmax(offline))].name}
    return out


def table(candidates: Sequence[Candidate]) -> str:
    """Markdown: each candidate's scores and ranks, best closed-loop first (best discriminator
    score first where there are no closed-loop scores)."""
    ranks = {k: rank_order([c.offline[k] for c in candidates]) for k in CRITERIA}
    evaluated = not any(math.isnan(c.closed_loop) for c in candidates)
    closed_rank = rank_order([c.closed_loop for c in candidates]) if evaluated else ranks[CRITERIA[0]]
    lines = ["| candidate | closed loop (rank) | discriminator (rank) | expert log-lik (rank) | -action MSE (rank) |",
             "|---|---|---|---|---|"]
    for i in sorted(range(len(candidates)), key=lambda i: closed_rank[i]):
        c = candidates[i]
        closed = f"{c.closed_loop:.1f} ({closed_rank[i]})" if evaluated else "not evaluated"
        lines.append(f"| {c.name} | {closed} | " + " | ".join(f"{c.offline[k]:.4g} ({ranks[k][i]})" for k in CRITERIA)
                     + " |")
    return "\n".join(lines)


def criteria_table(criteria: dict[str, dict]) -> str:
    """Markdown: compare()'s figures, one row per criterion."""
    return "\n".join(["| criterion | Spearman | Kendall | regret | top pick |", "|---|---|---|---|---|"] + [
        f"| {k} | {v['spearman']:.3f} | {v['kendall']:.3f} | {v['regret']:.1f} | {v['top_pick']} |"
        for k, v in criteria.items()])


def rank(dataset: str | Path, judge: str | Path, checkpoints: Sequence[str | Path],
         closed_loop: Callable[[Candidate], float] | None = None,
         progress: Callable[[int, Candidate], None] | None = None) -> tuple[list[Candidate], dict | None]:
    """Score each checkpoint offline (and with ``closed_loop``, in closed loop); returns the
    candidates and, where evaluated, ``compare``'s figures."""
    scorer = OfflineScorer(Checkpoint.load(judge), Dataset.load(dataset))
    candidates = []
    for i, path in enumerate(checkpoints, start=1):
        c = Candidate(Path(path).stem, str(path))
        c.offline = scorer.scores(Checkpoint.load(path))
        if closed_loop is not None:
            c.closed_loop = float(closed_loop(c))
        candidates.append(c)
        if progress is not None:
            progress(i, c)
    return candidates, compare(candidates) if closed_loop is not None and len(candidates) > 1 else None


def train_snapshots(dataset: str | Path, algorithm: str, output: str | Path, config: dict, seeds: int | Sequence[int],
                    take: Callable[[dict, dict | None], bool], name: str,
                    progress: Callable[[dict], None] | None = None,
                    snapshot_seeds: Sequence[int] | None = None) -> list[tuple[str, str]]:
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
                       should_stop=lambda: state["stop"])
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


def _take(rule: dict, p: dict, previous: dict | None) -> bool:
    if "steps" in rule:
        return p["step"] in rule["steps"]
    if "coil_stage_every" in rule:
        return p["stage"].endswith(" done") and p.get("curriculum_stage", 0) % rule["coil_stage_every"] == 0
    return False


def candidate_runs(budget: dict = FULL_BUDGET) -> list[TrainingRun]:
    """The candidate set's runs, in the order the candidates are listed (the judge first)."""
    n_bc, n_dwbc = budget["bc_steps"], budget["dwbc_steps"]
    return [
        TrainingRun("DWBC seed {seed}", "dwbc", {"steps": n_dwbc, "log_every": max(1, n_dwbc // 10)}, [0, 1],
                    {"steps": [n_dwbc // 5, n_dwbc // 2]}, [0]),
        TrainingRun("BC-all seed {seed}", "bc", {"steps": n_bc, "log_every": max(1, n_bc // 10)}, [0, 1],
                    {"steps": [n_bc // 10]}, [0]),
        TrainingRun("BC-expert seed {seed}", "bc_expert", {"steps": n_bc}, [0, 1]),
        TrainingRun("BC-top10% seed {seed}", "bc_topk", {"steps": n_bc, "top_percent": 10.0}, [0]),
        TrainingRun("COIL seed {seed}", "coil", budget["coil"], [0], {"coil_stage_every": budget["coil_snapshot_every"]},
                    [0]),
        TrainingRun("BCND seed {seed}", "bcnd", budget["bcnd"], [0]),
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
                            lambda p, prev: _take(run.take, p, prev), run.name, progress, run.snapshot_seeds)
    report(f"  {label}: {history[-1]['step'] if history else 0} steps in {time.monotonic() - t0:.0f} s, "
           f"{len(taken)} checkpoint(s)")
    curves = {}
    for s in run.seeds:  # the batch's progress follows its first seed
        curves[f"{run.name.format(seed=s)} final"] = history if s == run.seeds[0] else []
    return taken, curves


def train_candidates(dataset: str | Path, work: str | Path, budget: dict = FULL_BUDGET,
                     report: Callable[[str], None] = print,
                     curves: dict[str, list[dict]] | None = None,
                     workers: int | None = None) -> tuple[list[Candidate], str]:
    """Train the candidate set on ``dataset``; returns (candidates, the judge: DWBC seed 0's final checkpoint).
    ``curves`` (if given) collects each final run's progress, by candidate name (the first seed of a
    batched run). The runs (seeds of one algorithm batched together) go to ``workers`` processes (default:
    one per core, at most 2; 1: in this process), and the candidates come out in the same order whatever
    finishes first."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    runs = candidate_runs(budget)
    workers = min(2, os.cpu_count() or 1) if workers is None else int(workers)
    if workers <= 1:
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
