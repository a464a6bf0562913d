"""A learner's history: every episode an online learner ran while it learned, in training order.

COIL's ``final`` buffer is the trajectory buffer of one online run, policy
after policy, exploration included. ``benchmarks/learners.py`` records it for
the learners that say ``record_history`` (``hopper_history`` and the like),
and ``corpora`` writes it as the ``final`` bag.

What is kept is what regenerates the run exactly, and no more: each episode's
reset seed and the actions the environment executed. MuJoCo's step is
deterministic and the gymnasium locomotion tasks add noise only at reset, so
``SimTask.reset(seed)`` followed by the same actions gives the same states,
observations and rewards, bit for bit (``tests/unit/test_learning_history.py``
checks the returns against the learner's own). Observations would be about 3x
the bytes of the actions and are derived data.

The learner executes its actions rounded to float16 (relative error at most
2**-11, far below its exploration noise), so the record is exact in half the
bytes: a 1M-step history of a 6-joint body is 12 MB before compression.

Format ``oil-learning-history`` version 1: ``<learner>/history/chunk_NNNN.npz``,
one per saved state of the learner, episodes in training order within and
across chunks. Each holds:

  format, version     the format's name and version (0-d arrays)
  seeds               int64 [E]: the seed the episode was reset with
  start_steps         int64 [E]: the learner's env steps before the episode began
  snapshots           int32 [E]: the last snapshot written before it began
                      (``snapshot_NNNN.safetensors`` of the same learner)
  lengths             int32 [E]: steps
  returns             float64 [E]: undiscounted return, as the learner saw it
  terminated          bool [E]: the task ended it (else the time limit cut it)
  wall_s              float64 [E]: the learner's wall clock when it ended
  actions             float16 [sum(lengths), act_dim]: the executed actions,
                      in the environment's actuator order

Only whole episodes are kept: the one running when a learner is stopped is
dropped with the rest of the unsaved state (a resumed run starts a new one).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "oil-learning-history"
VERSION = 1
SEED0 = 10_000_000  # episode i of a learner's history is reset with seed SEED0 + i
_ARRAYS = ("seeds", "start_steps", "snapshots", "lengths", "returns", "terminated", "wall_s")


@dataclass(frozen=True)
class RecordedEpisode:
    seed: int
    start_step: int
    snapshot: int
    length: int
    episode_return: float
    terminated: bool
    wall_s: float
    actions: np.ndarray  # float16 [length, act_dim], actuator order


class HistoryError(ValueError):
    """A history chunk is missing, of another format, or inconsistent."""


def chunk_path(folder: Path, index: int) -> Path:
    return Path(folder) / "history" / f"chunk_{index:04d}.npz"


def write_chunk(path: Path, episodes: Sequence[RecordedEpisode], act_dim: int) -> None:
    """Write ``episodes`` to ``path`` (a temporary name, then renamed)."""
    from oil_nodes.atomic import write_with

    columns = {
        "seeds": np.array([e.seed for e in episodes], dtype=np.int64),
        "start_steps": np.array([e.start_step for e in episodes], dtype=np.int64),
        "snapshots": np.array([e.snapshot for e in episodes], dtype=np.int32),
        "lengths": np.array([e.length for e in episodes], dtype=np.int32),
        "returns": np.array([e.episode_return for e in episodes], dtype=np.float64),
        "terminated": np.array([e.terminated for e in episodes], dtype=np.bool_),
        "wall_s": np.array([e.wall_s for e in episodes], dtype=np.float64),
    }
    actions = (np.concatenate([e.actions for e in episodes]) if episodes
               else np.zeros((0, act_dim))).astype(np.float16)
    write_with(path, lambda tmp: np.savez_compressed(tmp, format=np.array(FORMAT), version=np.array(VERSION),
                                                     actions=actions, **columns))


def read_chunk(path: Path) -> list[RecordedEpisode]:
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["format"]) != FORMAT or int(z["version"]) != VERSION:
                raise HistoryError(f"{path}: format {z['format']} version {z['version']}, "
                                   f"not {FORMAT} version {VERSION}")
            cols = {k: z[k] for k in _ARRAYS}
            actions = z["actions"]
    except (OSError, KeyError, ValueError) as exc:
        if isinstance(exc, HistoryError):
            raise
        raise HistoryError(f"{path}: not a readable history chunk ({exc})") from exc
    ends = np.cumsum(cols["lengths"])
    if (ends[-1] if len(ends) else 0) != len(actions):
        raise HistoryError(f"{path}: lengths add up to {int(ends[-1]) if len(ends) else 0}, "
                           f"actions has {len(actions)} rows")
    return [RecordedEpisode(int(cols["seeds"][i]), int(cols["start_steps"][i]), int(cols["snapshots"][i]),
                            int(cols["lengths"][i]), float(cols["returns"][i]), bool(cols["terminated"][i]),
                            float(cols["wall_s"][i]), actions[end - cols["lengths"][i]:end])
            for i, end in enumerate(ends)]


def chunk_files(folder: Path) -> list[Path]:
    return sorted((Path(folder) / "history").glob("chunk_*.npz"))


def read_history(folder: Path) -> Iterator[RecordedEpisode]:
    """Every recorded episode of the learner in ``folder``, in training order."""
    for path in chunk_files(folder):
        yield from read_chunk(path)


def spec_actions(task, episode: RecordedEpisode) -> np.ndarray:
    """The episode's actions in ``task``'s (a SimTask's) spec order, float64, for ``task.step``."""
    to_spec = np.array([task.actuated_joints.index(j) for j in task.spec.action.joints], dtype=int)
    return episode.actions.astype(np.float64)[:, to_spec]


def replay(task, episode: RecordedEpisode) -> Iterator[np.ndarray]:
    """Reset ``task`` as the learner's environment was and yield, step by step, the action to step it with."""
    actions = spec_actions(task, episode)
    task.reset(episode.seed)
    yield from actions
