"""Serving a policy safely: every cycle ends in a command within the limits,
the configured safe command, or nothing; never NaN, infinity or an
out-of-limit value.

ROS-free (the policy_server node is a thin shell around ``CommandGuard``).
One cycle: an observation, or the reason there is none (missing topic,
wrong size, non-finite, stale), goes in; a ``Decision`` comes out. The
policy can be swapped between cycles; a checkpoint made for other topics,
fields or limits is refused with what differs, and the old one keeps running.
A spec with cameras: the observation carries each camera's latest frame (the
assembler decoded it, observe.py), and the policy acts on the vector and the
frames together; a frame missing or of another shape than the spec's is an
invalid observation.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from oil_nodes.checkpoint import Checkpoint
from oil_nodes.observe import Observation
from oil_nodes.spec import TaskSpec

SAFE_COMMANDS = ("hold", "zero", "none")  # hold: the last command sent; none: send nothing
OK, SAFE, NO_COMMAND = "ok", "safe_command", "no_command"
# What went wrong with a cycle's observation: the diagnostics counter it adds to.
STALE, INVALID, MISSING = "stale_observations", "invalid_observations", "missing_topics"


class PolicyMismatch(ValueError):
    """A checkpoint that cannot serve the configured spec; says what differs."""


@dataclass
class Decision:
    command: np.ndarray | None  # None: publish nothing
    status: str  # OK, SAFE or NO_COMMAND
    reason: str = ""
    observation_stamp_ns: int = 0
    inference_ms: float = 0.0


@dataclass
class Counters:
    commands_published: int = 0
    safe_commands: int = 0
    stale_observations: int = 0
    invalid_observations: int = 0
    missing_topics: int = 0
    no_commands: int = 0


def check_compatible(configured: TaskSpec, checkpoint: Checkpoint) -> None:
    diffs = configured.differences(checkpoint.spec)
    if diffs:
        raise PolicyMismatch(f"checkpoint {checkpoint.path} was trained for other topics than this server serves: "
                             + "; ".join(diffs))


def zero_command(spec: TaskSpec) -> np.ndarray:
    """Zero, moved into the limits where zero lies outside them."""
    return np.clip(np.zeros(spec.action_dim), spec.action.low, spec.action.high)


class CommandGuard:
    def __init__(self, spec: TaskSpec, checkpoint: Checkpoint, safe_command: str = "hold",
                 stale_periods: float = 3.0):
        if safe_command not in SAFE_COMMANDS:
            raise ValueError(f"safe_command {safe_command!r} is not one of {', '.join(SAFE_COMMANDS)}")
        if not stale_periods > 0:
            raise ValueError(f"stale_periods must be positive, got {stale_periods}")
        check_compatible(spec, checkpoint)
        self.spec = spec
        self.checkpoint = checkpoint
        self.safe_command = safe_command
        self.stale_ns = int(stale_periods * spec.period_s * 1e9)
        self.low = np.asarray(spec.action.low, dtype=np.float64)
        self.high = np.asarray(spec.action.high, dtype=np.float64)
        self.last_command: np.ndarray | None = None
        self.counters = Counters()
        self._swap = threading.Lock()

    @property
    def policy_id(self) -> str:
        return self.checkpoint.policy_id

    def swap(self, checkpoint: Checkpoint) -> None:
        """Serve ``checkpoint`` from the next cycle on (raises, keeping the old one, if it does not fit)."""
        check_compatible(self.spec, checkpoint)
        with self._swap:
            self.checkpoint = checkpoint

    def age_problem(self, obs: Observation, now_ns: int) -> str:
        age = now_ns - obs.stamp_ns
        if age > self.stale_ns:
            # Hours off: the stamps come from another clock (a simulator's /clock, say).
            hint = " (stamps from another clock? set use_sim_time as the robot needs)" if age > 3600e9 else ""
            return f"observation {age / 1e9:.3f} s old (limit {self.stale_ns / 1e9:.3f} s){hint}"
        return ""

    def decide(self, obs: Observation | None, now_ns: int, problem: str = "", kind: str = "",
               stamp_ns: int = 0) -> Decision:
        """One cycle. ``problem`` (with its counter ``kind``) says why ``obs`` is unusable;
        ``stamp_ns``: the stamp of the message that made it so, where there is no ``obs``."""
        if not problem and obs is not None:
            if obs.vector.shape != (self.spec.obs_dim,):
                problem, kind = f"observation of size {obs.vector.size}, the policy takes {self.spec.obs_dim}", INVALID
            elif not np.isfinite(obs.vector).all():
                bad = [n for n, v in zip(self.spec.observation_names(), obs.vector) if not math.isfinite(v)]
                problem, kind = f"non-finite observation values: {', '.join(bad)}", INVALID
            elif self.frame_problem(obs):
                problem, kind = self.frame_problem(obs), INVALID
            else:
                problem = self.age_problem(obs, now_ns)
                kind = STALE if problem else ""
        if problem:
            setattr(self.counters, kind, getattr(self.counters, kind) + 1)
            return self.fallback(problem, obs.stamp_ns if obs is not None else stamp_ns)
        t0 = time.perf_counter()
        command = self.policy_command(obs)
        inference_ms = (time.perf_counter() - t0) * 1e3
        if command is None:  # a broken policy: never pass NaN on
            return self.fallback("the policy returned non-finite values", obs.stamp_ns, inference_ms)
        self.last_command = command
        self.counters.commands_published += 1
        return Decision(command, OK, "", obs.stamp_ns, inference_ms)

    def frame_problem(self, obs: Observation) -> str:
        """What is wrong with the observation's camera frames for this spec ('' if nothing)."""
        for cam in self.spec.cameras:
            frame = obs.frames.get(cam.name)
            if frame is None:
                return f"no frame from camera {cam.name} ({cam.topic})"
            if frame.shape != cam.shape or frame.dtype != cam.dtype:
                return (f"camera {cam.name}: frame {frame.shape} {frame.dtype}, the policy takes "
                        f"{cam.shape} {cam.dtype}")
        return ""

    def policy_command(self, obs: Observation) -> np.ndarray | None:
        """The policy's action for ``obs`` within the limits; None if it is not finite."""
        with self._swap:
            checkpoint = self.checkpoint
        if self.spec.cameras:
            action = checkpoint.act(obs.vector, frames=obs.frames)
        else:
            action = checkpoint.act(obs.vector)
        return np.clip(action, self.low, self.high) if np.isfinite(action).all() else None

    def fallback(self, reason: str, stamp_ns: int = 0, inference_ms: float = 0.0) -> Decision:
        """The configured safe command (or none) for a cycle that has no usable action."""
        command = None
        if self.safe_command == "zero":
            command = zero_command(self.spec)
        elif self.safe_command == "hold" and self.last_command is not None:
            command = self.last_command
        if command is None:
            self.counters.no_commands += 1
            return Decision(None, NO_COMMAND, reason, stamp_ns, inference_ms)
        self.counters.safe_commands += 1
        return Decision(command, SAFE, reason, stamp_ns, inference_ms)


class ActionComparison:
    """Policy actions against recorded commands (a bag replayed), per dimension.

    Pairing: a recorded command answers the observation published just before
    it. Both come from one player, so their publication times (DDS source
    timestamps) say which that is, however delivery reorders the two topics
    or drops an observation. A command waits until a later observation has
    been seen (or ``flush``), then pairs with the newest prediction published
    before it, unless that one is paired already (its own observation was lost)
    or had no usable action."""

    def __init__(self, dim: int, window: int = 64):
        self.count = 0
        self.abs_sum = np.zeros(dim)
        self.sq_sum = np.zeros(dim)
        self._predictions: deque = deque(maxlen=window)  # [published_ns, action or None, paired]
        self._recorded: deque = deque()  # (published_ns, action)

    def predicted(self, published_ns: int, action: np.ndarray | None) -> None:
        """The policy's action (None: the cycle had none) for an observation published at ``published_ns``."""
        self._predictions.append([published_ns, action, False])
        while self._recorded and self._recorded[0][0] < published_ns:
            self._pair(*self._recorded.popleft())

    def recorded(self, published_ns: int, action: np.ndarray) -> None:
        self._recorded.append((published_ns, action))

    def flush(self) -> None:
        while self._recorded:
            self._pair(*self._recorded.popleft())

    def _pair(self, published_ns: int, recorded: np.ndarray) -> None:
        before = [p for p in self._predictions if p[0] < published_ns]
        if before and not before[-1][2] and before[-1][1] is not None:
            before[-1][2] = True
            self.add(before[-1][1], recorded)

    def add(self, predicted: np.ndarray, recorded: np.ndarray) -> None:
        err = np.asarray(predicted, dtype=np.float64) - np.asarray(recorded, dtype=np.float64)
        self.count += 1
        self.abs_sum += np.abs(err)
        self.sq_sum += err * err

    @property
    def mean_abs(self) -> np.ndarray:
        return self.abs_sum / max(self.count, 1)

    @property
    def rmse(self) -> np.ndarray:
        return np.sqrt(self.sq_sum / max(self.count, 1))

    def table(self, names: list[str]) -> str:
        rows = [f"{n}: mean |error| {a:.4f}, rmse {r:.4f}" for n, a, r in zip(names, self.mean_abs, self.rmse)]
        return f"{self.count} recorded commands compared\n  " + "\n  ".join(rows)
