"""The dataset on the device: ``TransitionData`` (every transition as float32
tensors, the episode table beside them) and minibatches drawn from it with
each seed's own ``torch.Generator``.

With cameras, the frames stay in the dataset's memory-mapped files: ``obs``
is then a ``FlatObservations``, which indexed by transitions gives the flat
observations (``vision``: the normalised vector, then each camera's pixels)
of those rows only, reading their frames from the files; the minibatches of
``sample``/``sample_members`` get DrQ's random shift from the same generator
that drew them (a resumed or batched run draws exactly the same)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from oil_nodes.learn.preprocessing import ActionScaler, Normalizer
from oil_nodes.learn.vision import random_shift

MEMORY_BUDGET = 1 << 28  # bytes of flat observations evaluated at once (COIL scores, BCND weights, DWBC's d)


class FlatObservations:
    """Flat observations by transition index, frames read from the dataset's files for those rows only."""

    def __init__(self, vector: Tensor, frames: Sequence[Any], shapes: Sequence[tuple[int, ...]]):
        self.vector, self.frames, self.shapes = vector, list(frames), [tuple(s) for s in shapes]
        self.device = vector.device
        width = vector.shape[1] + sum(int(np.prod(s)) for s in self.shapes)
        self.shape = (vector.shape[0], width)

    def __len__(self) -> int:
        return self.shape[0]

    def camera_frames(self, pick: Tensor) -> list[Tensor]:
        """Each camera's frames of transitions ``pick`` (any shape): float32 [*pick.shape, H, W, C]."""
        rows = pick.reshape(-1).cpu().numpy()
        unique, inverse = np.unique(rows, return_inverse=True)  # each row read once, in file order
        out = []
        for store, shape in zip(self.frames, self.shapes):
            block = np.asarray(store[unique])[inverse].astype(np.float32)
            out.append(torch.from_numpy(block).to(self.device).view(*pick.shape, *shape))
        return out

    def take(self, pick: Tensor, generators: Sequence[torch.Generator] | None = None, pad: int = 0) -> Tensor:
        """Flat observations [*pick.shape, width]; with ``generators`` (one per row of
        ``pick``'s first dimension), each row's images randomly shifted by its generator."""
        parts = [self.vector[pick]]
        for images in self.camera_frames(pick):
            if generators is not None and pad > 0:
                flat = images.reshape(len(generators), -1, *images.shape[-3:])
                images = torch.stack([random_shift(flat[k], pad, g) for k, g in enumerate(generators)])
            parts.append(images.reshape(*pick.shape, -1))
        return torch.cat(parts, -1)

    def __getitem__(self, pick: Tensor) -> Tensor:
        return self.take(torch.as_tensor(pick, device=self.device))


class TransitionData:
    """Every transition of a dataset on ``device``: ``obs`` [N, obs_dim]
    normalised, ``act`` [N, act_dim] in [-1, 1] (float32), plus the episode
    table as NumPy (start, length, return, label)."""

    def __init__(self, dataset: Any, normalizer: Normalizer, scaler: ActionScaler, device: torch.device,
                 shift_pad: int = 0):
        obs = np.asarray(dataset.observations, dtype=np.float64)
        act = np.asarray(dataset.actions, dtype=np.float64)
        if obs.ndim != 2 or act.ndim != 2 or len(obs) != len(act):
            raise ValueError(f"dataset: observations {obs.shape} and actions {act.shape} do not pair up")
        if obs.shape[1] != normalizer.dim or act.shape[1] != scaler.dim:
            raise ValueError(f"dataset: obs_dim {obs.shape[1]} / act_dim {act.shape[1]}, the normaliser and "
                             f"action limits have {normalizer.dim} / {scaler.dim}")
        if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(act))):
            raise ValueError("dataset: observations or actions are not finite")
        self.device = device
        self.obs = torch.as_tensor(normalizer.normalize(obs), dtype=torch.float32, device=device)
        self.vector_dim = int(obs.shape[1])
        self.cameras = tuple(getattr(dataset.spec, "cameras", ()))
        self.shift_pad = int(shift_pad)
        if self.cameras:
            stores = [dataset.frames(c.name) for c in self.cameras]
            for cam, store in zip(self.cameras, stores):
                if tuple(store.shape) != (len(obs), *cam.shape):
                    raise ValueError(f"dataset: camera {cam.name} has frames {tuple(store.shape)}, "
                                     f"expected {(len(obs), *cam.shape)}")
            self.obs = FlatObservations(self.obs, stores, [c.shape for c in self.cameras])
        self.act = torch.as_tensor(scaler.to_unit(act, obs), dtype=torch.float32, device=device)
        eps = list(dataset.episodes)
        self.starts = np.array([e.start for e in eps], dtype=np.int64)
        self.lengths = np.array([e.length for e in eps], dtype=np.int64)
        self.returns, self.terminated = returns_and_terminations(eps)
        self.labels = [e.label for e in eps]
        self.num_episodes = len(eps)
        if np.any(self.starts + self.lengths > len(obs)) or np.any(self.starts < 0):
            raise ValueError("dataset: the episode table runs outside the arrays")

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.act.shape[1])

    def episode_ids(self, label: str | None = None) -> np.ndarray:
        """Episodes with at least one transition (and ``label``, if given)."""
        keep = [i for i in range(self.num_episodes) if self.lengths[i] > 0 and (label is None or self.labels[i] == label)]
        return np.array(keep, dtype=np.int64)

    def segments(self, episode_ids: Sequence[int]) -> tuple[Tensor, Tensor, Tensor]:
        """For episodes ``episode_ids`` (in that order): (transition index [M],
        segment id [M] in 0..P-1, lengths [P]) on the device, built without a
        Python loop over steps."""
        ids = torch.as_tensor(np.asarray(episode_ids, dtype=np.int64), device=self.device)
        starts = torch.as_tensor(self.starts, device=self.device)[ids]
        lengths = torch.as_tensor(self.lengths, device=self.device)[ids]
        seg = torch.repeat_interleave(torch.arange(len(ids), device=self.device), lengths)
        offsets = torch.cumsum(lengths, 0) - lengths
        pos = torch.arange(seg.numel(), device=self.device) - offsets[seg]
        return starts[seg] + pos, seg, lengths

    def index(self, episode_ids: Sequence[int]) -> Tensor:
        """Transition indices [M] of the episodes ``episode_ids``."""
        return self.segments(episode_ids)[0]

    def chunk_size(self, default: int, copies: int = 1) -> int:
        """Transitions evaluated at once: ``default``, fewer when flat observations
        (``copies`` of each) would pass MEMORY_BUDGET."""
        return max(1, min(default, MEMORY_BUDGET // (4 * self.obs_dim * copies)))

    def observations(self, pick: Tensor, generators: Sequence[torch.Generator] | None = None) -> Tensor:
        """Observations of transitions ``pick``; a training batch's (``generators``:
        one per row of ``pick``) get the random shift with images."""
        if not self.cameras:
            return self.obs[pick]
        return self.obs.take(pick, generators, self.shift_pad)

    def sample(self, index: Tensor, batch_size: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """A minibatch drawn uniformly with replacement from the transitions ``index``."""
        pick = index[torch.randint(index.numel(), (batch_size,), generator=generator, device=self.device)]
        return self.observations(pick.unsqueeze(0), [generator])[0], self.act[pick]

    def sample_members(self, indices: Sequence[Tensor], batch_size: int,
                       generators: Sequence[torch.Generator]) -> tuple[Tensor, Tensor]:
        """One minibatch per member, [K, B, .]: member k draws uniformly with
        replacement from the transitions ``indices[k]`` with ``generators[k]``
        (the same draws as ``sample`` makes for a single run of that seed)."""
        picks = [index[torch.randint(index.numel(), (batch_size,), generator=g, device=self.device)]
                 for index, g in zip(indices, generators)]
        pick = torch.stack(picks)
        return self.observations(pick, generators), self.act[pick]


def top_fraction(returns: np.ndarray, ids: np.ndarray, percent: float) -> np.ndarray:
    """The ceil(percent% of |ids|) episodes of ``ids`` with the highest returns
    (at least one; ties broken by episode order)."""
    n = max(1, int(math.ceil(len(ids) * float(percent) / 100.0 - 1e-9)))
    order = np.argsort(-returns[ids], kind="stable")
    return np.sort(ids[order[:n]])


def returns_and_terminations(episodes: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """Each episode's return, and whether it ended terminated: what ``failed_episodes`` reads."""
    return (np.array([e.episode_return for e in episodes], dtype=np.float64),
            np.array([e.outcome == "terminated" for e in episodes], dtype=bool))


def completed_median(returns: np.ndarray, terminated: np.ndarray, ids: np.ndarray) -> float | None:
    """The median return of the episodes of ``ids`` that ran their time (None: none did)."""
    ids = np.asarray(ids, dtype=np.int64)
    ran = ids[~terminated[ids]]
    return float(np.median(returns[ran])) if ran.size else None


def failed_episodes(returns: np.ndarray, terminated: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Of episodes ``ids``, those that ended terminated with less return than the median of
    those of ``ids`` that ran their time (on a locomotion task, falls; an episode ended early
    by a task done scores higher and stays). None where no episode of ``ids`` ran its time."""
    ids = np.asarray(ids, dtype=np.int64)
    median = completed_median(returns, terminated, ids)
    if median is None:
        return ids[:0]
    return ids[terminated[ids] & (returns[ids] < median)]
