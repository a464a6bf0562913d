"""The sim bridge's bookkeeping, without ROS: episodes, seeds, labels, the clock,
and which command answers which state.

The `sim_bridge` node only turns what this returns into messages. Episodes
are numbered from 0; each is started by ``reset`` (a seed, or the next of the
bridge's own sequence) and ends when the task terminates or truncates it, or
when ``stop`` is called (no command came: "timeout"; shut down: "stopped").

The clock: every published state gets a stamp of its own. A reset advances
the clock by one control period, so the first state of an episode is never
stamped like the last state of the one before (a policy acting once per
stamp would otherwise skip it), and the clock never runs backwards.

Lock-step: a policy answers every state it receives with one command. The
session counts the states published and not yet answered; a command that
arrives while more than one is outstanding answers an older state (say the
final state of the previous episode) and is dropped, so the next step is
always driven by the command for the state just published. The node sends
the pending state again (same stamp, same content) until a command answers
it; a policy acts once per stamp, so a copy it has already answered costs
nothing, and one it missed (not yet subscribed, not yet active) is answered.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from oil_nodes.sim.tasks import SimTask

OUTCOMES = ("terminated", "truncated", "timeout", "stopped")


@dataclass(frozen=True)
class EpisodeStart:
    episode: int
    seed: int
    label: str
    source: str
    stamp_ns: int


@dataclass(frozen=True)
class EpisodeEnd:
    episode: int
    seed: int
    label: str
    source: str
    stamp_ns: int
    outcome: str  # one of OUTCOMES
    steps: int
    episode_return: float


class BridgeSession:
    def __init__(self, task: SimTask, first_seed: int = 0, command_timeout_s: float = 1.0):
        self.task = task
        self.next_seed = int(first_seed)
        self.command_timeout_s = float(command_timeout_s)
        self.episode = -1
        self.current: EpisodeStart | None = None
        self.last_command_time = time.monotonic()
        self.resets = 0
        self.unanswered = 0  # states published and not yet answered by a command
        self.period_ns = int(round(task.dt * 1e9))

    @property
    def stamp_ns(self) -> int:
        """The sim clock: physics time plus one control period per reset."""
        return self.task.sim_time_ns + self.resets * self.period_ns

    def state_published(self) -> None:
        self.unanswered += 1

    def answers_latest_state(self) -> bool:
        """Count one command in; True when it answers the newest published state."""
        self.unanswered = max(self.unanswered - 1, 0)
        return self.unanswered == 0

    @property
    def running(self) -> bool:
        return self.current is not None

    def reset(self, seed: int | None = None, label: str = "", source: str = "") -> EpisodeStart:
        """Start the next episode (ending none: call ``stop`` first if one runs)."""
        seed = self.next_seed if seed is None else int(seed)
        self.next_seed = seed + 1
        self.episode += 1
        self.resets += 1
        self.task.reset(seed)
        self.last_command_time = time.monotonic()
        self.current = EpisodeStart(self.episode, seed, label, source, self.stamp_ns)
        return self.current

    def note_command(self) -> None:
        """A command arrived (the clock of ``command_overdue``)."""
        self.last_command_time = time.monotonic()

    def step(self, action: np.ndarray) -> tuple[float, EpisodeEnd | None]:
        """Apply one command for one control step: (reward, the end if it ended)."""
        if self.current is None:
            raise RuntimeError("no episode running: reset first")
        result = self.task.step(action)
        end = None
        if result.terminated or result.truncated:
            end = self._end("terminated" if result.terminated else "truncated")
        return result.reward, end

    def command_overdue(self, timeout_s: float | None = None) -> bool:
        """True when a running episode has waited longer than the timeout
        (``command_timeout_s`` unless given) for a command."""
        limit = self.command_timeout_s if timeout_s is None else timeout_s
        return self.running and time.monotonic() - self.last_command_time > limit

    def stop(self, outcome: str) -> EpisodeEnd | None:
        """End the running episode early ("timeout" or "stopped"); None if none runs."""
        if outcome == "timeout":
            self.unanswered = 0  # the policy is gone: start counting afresh
        return self._end(outcome) if self.current is not None else None

    def _end(self, outcome: str) -> EpisodeEnd:
        assert outcome in OUTCOMES
        start, self.current = self.current, None
        return EpisodeEnd(
            start.episode, start.seed, start.label, start.source, self.stamp_ns,
            outcome, self.task.steps, self.task.episode_return,
        )
