"""Closed-loop evaluation in-process: seeded episodes, returns, normalized score.

The observation is built by the task spec from message-like objects, exactly as
the policy server builds it from live topics (``task.observation()``), so an
in-process score and a score over ROS measure the same thing.

This module does not import rclpy.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

ActFn = Callable[[np.ndarray], Any]

OUTCOMES = ("terminated", "truncated", "max_steps")


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    return_: float
    length: int
    outcome: str  # "terminated" (the task ended it), "truncated" (time limit), "max_steps"


@dataclass(frozen=True)
class EvaluationSummary:
    returns: tuple[float, ...]
    lengths: tuple[int, ...]
    mean: float
    std: float
    normalized_score: float  # of the mean return: 0 random, 100 expert
    normalized_scores: tuple[float, ...] = ()  # per episode, same scale
    episodes: tuple[EpisodeResult, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "returns": list(self.returns),
            "lengths": list(self.lengths),
            "mean": self.mean,
            "std": self.std,
            "normalized_score": self.normalized_score,
            "normalized_scores": list(self.normalized_scores),
            "seeds": [e.seed for e in self.episodes],
            "outcomes": [e.outcome for e in self.episodes],
        }


def run_episode(task: Any, act_fn: ActFn, seed: int, max_steps: int | None = None) -> EpisodeResult:
    """One episode of ``task`` from ``reset(seed)``, ``act_fn(obs) -> action``
    each control step, until terminated, truncated or ``max_steps``.

    If ``act_fn`` has a ``reset(seed)`` method (a demonstrator, a stateful
    policy) it is called first with the same seed. One with a ``spec`` (a
    demonstrator) gets the observation of its own spec: a camera task's
    privileged expert reads the target the task's own vector leaves out.
    """
    reset = getattr(act_fn, "reset", None)
    if callable(reset):
        reset(seed)
    act = getattr(act_fn, "act", act_fn)
    spec = getattr(act_fn, "spec", None) or task.spec
    task.reset(seed)
    limit = task.max_episode_steps if max_steps is None else min(int(max_steps), task.max_episode_steps)
    total, outcome = 0.0, "max_steps"
    for _ in range(limit):
        step = task.step(act(spec.observation_vector(task.latest_messages())))
        total += step.reward
        if step.terminated:
            outcome = "terminated"
            break
        if step.truncated:
            outcome = "truncated"
            break
    return EpisodeResult(seed=int(seed), return_=float(total), length=int(task.steps), outcome=outcome)


def evaluate(
    task: Any,
    policy: ActFn | Callable[[int], ActFn],
    seeds: Iterable[int] | int,
    max_steps: int | None = None,
    factory: bool | None = None,
) -> EvaluationSummary:
    """Run one episode per seed (``seeds``: an iterable, or N for seeds 0..N-1).

    ``policy`` is an act function (or an object with ``act``/``reset``), or a
    factory ``seed -> act function`` called per episode (say so with
    ``factory=True``; by default a plain function of one argument that is not
    an object with ``act`` is treated as an act function).
    """
    seeds = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not seeds:
        raise ValueError("evaluate: no seeds")
    episodes = []
    for s in seeds:
        act_fn = policy(s) if factory else policy
        episodes.append(run_episode(task, act_fn, s, max_steps))
    return summarize(task, episodes)


def summarize(task: Any, episodes: Sequence[EpisodeResult]) -> EvaluationSummary:
    returns = np.array([e.return_ for e in episodes], dtype=np.float64)
    return EvaluationSummary(
        returns=tuple(float(r) for r in returns),
        lengths=tuple(int(e.length) for e in episodes),
        mean=float(returns.mean()),
        std=float(returns.std()),
        normalized_score=float(task.normalized_score(float(returns.mean()))),
        normalized_scores=tuple(float(task.normalized_score(float(r))) for r in returns),
        episodes=tuple(episodes),
    )


def random_policy(task: Any, seed: int = 0) -> ActFn:
    """Uniform random actions within the task's limits (the 0 of the score)."""
    rng = np.random.default_rng(seed)

    class _Random:
        def reset(self, episode_seed: int) -> None:
            nonlocal rng
            rng = np.random.default_rng(np.random.SeedSequence([seed, int(episode_seed)]))

        def act(self, obs: np.ndarray) -> np.ndarray:
            return rng.uniform(task.action_low, task.action_high)

    return _Random()
