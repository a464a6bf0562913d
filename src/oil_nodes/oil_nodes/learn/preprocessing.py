"""The observation normaliser and the action scaler: the two maps between a
task's units and what a policy sees, both stored in every checkpoint (so
serving needs only this module and ``policy``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor


class Normalizer:
    """``(obs - mean) / (std + eps)``; from dataset statistics (DWBC code: the
    mean/std of all states, std + 1e-3). ``Normalizer.identity(dim)`` leaves
    observations as they are (COIL code: ``scale_env_with_demo_stats: false``)."""

    def __init__(self, mean: Sequence[float], std: Sequence[float], eps: float = 1e-3):
        self.mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        self.std = np.asarray(std, dtype=np.float64).reshape(-1)
        self.eps = float(eps)
        if self.mean.shape != self.std.shape:
            raise ValueError(f"Normalizer: mean has {self.mean.size} values, std {self.std.size}")
        if not (np.all(np.isfinite(self.mean)) and np.all(np.isfinite(self.std))):
            raise ValueError("Normalizer: mean/std not finite")
        if np.any(self.std + self.eps <= 0):
            raise ValueError("Normalizer: std + eps must be > 0 in every dimension")
        self._scale = 1.0 / (self.std + self.eps)
        self._cache: dict[str, tuple[Tensor, Tensor]] = {}

    @classmethod
    def from_dataset(cls, dataset: Any, eps: float = 1e-3) -> Normalizer:
        s = dataset.stats["observations"]
        return cls(s["mean"], s["std"], eps)

    @classmethod
    def identity(cls, dim: int) -> Normalizer:
        return cls(np.zeros(dim), np.ones(dim), 0.0)

    @property
    def dim(self) -> int:
        return int(self.mean.size)

    def normalize(self, obs: Any) -> Any:
        """NumPy in, float64 NumPy out; a tensor in, a tensor out (its dtype/device)."""
        if isinstance(obs, Tensor):
            key = f"{obs.device}:{obs.dtype}"
            if key not in self._cache:
                self._cache[key] = (torch.as_tensor(self.mean, dtype=obs.dtype, device=obs.device),
                                    torch.as_tensor(self._scale, dtype=obs.dtype, device=obs.device))
            m, k = self._cache[key]
            return (obs - m) * k
        return (np.asarray(obs, dtype=np.float64) - self.mean) * self._scale

    __call__ = normalize

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist(), "eps": self.eps}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        return cls(d["mean"], d["std"], d.get("eps", 1e-3))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Normalizer) and self.to_dict() == other.to_dict()


class ActionScaler:
    """The task's action box [low, high] <-> the policy's [-1, 1].

    Relative actions (the spec's ``action.relative_to`` and ``max_step``): the policy's [-1, 1]
    is the step from an observed value (a joint's measured position) to the action (its
    target), within +-max_step; ``offset_index`` says which observation entry each action
    dimension is relative to, and the conversions then need the observation. A position
    target is a few milliradians from where the joint is: as a fraction of the whole box, a
    step is finer than a tanh policy resolves."""

    def __init__(self, low: Sequence[float], high: Sequence[float], offset_index: Sequence[int] | None = None):
        self.low = np.asarray(low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(high, dtype=np.float64).reshape(-1)
        if self.low.shape != self.high.shape:
            raise ValueError(f"ActionScaler: low has {self.low.size} values, high {self.high.size}")
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high))):
            raise ValueError("ActionScaler: action limits must be finite (a tanh policy needs a box)")
        if np.any(self.high <= self.low):
            raise ValueError(f"ActionScaler: high must exceed low ({self.low.tolist()} .. {self.high.tolist()})")
        self.offset_index = None if offset_index is None else np.asarray(offset_index, dtype=np.int64).reshape(-1)
        if self.offset_index is not None and self.offset_index.shape != self.low.shape:
            raise ValueError(f"ActionScaler: {self.offset_index.size} offset indices for {self.low.size} actions")
        self._half = 0.5 * (self.high - self.low)
        self._mid = 0.5 * (self.high + self.low)

    @classmethod
    def from_spec(cls, spec: Any) -> ActionScaler:
        """The spec's action box; with ``action.relative_to``, the box of the steps, +-``max_step``."""
        index = spec.relative_index()
        if index is None:
            return cls(spec.action.low, spec.action.high)
        step = np.asarray(spec.action.max_step, dtype=np.float64)
        return cls(-step, step, index)

    @property
    def dim(self) -> int:
        return int(self.low.size)

    @property
    def relative(self) -> bool:
        return self.offset_index is not None

    def _offset(self, obs: Any) -> Any:
        if obs is None:
            raise ValueError("ActionScaler: relative actions need the observation they are relative to")
        return np.asarray(obs, dtype=np.float64)[..., self.offset_index]

    def to_unit(self, action: Any, obs: Any = None) -> np.ndarray:
        """Spec units -> [-1, 1] (clipped: a logged action beyond the limits is the limit)."""
        a = np.asarray(action, dtype=np.float64)
        if self.relative:
            a = a - self._offset(obs)
        return np.clip((a - self._mid) / self._half, -1.0, 1.0)

    def from_unit(self, unit: Any, obs: Any = None) -> np.ndarray:
        """[-1, 1] -> spec units, clipped to the limits (of the step, for relative actions)."""
        a = np.clip(self._mid + np.asarray(unit, dtype=np.float64) * self._half, self.low, self.high)
        return a + self._offset(obs) if self.relative else a

    def to_dict(self) -> dict[str, Any]:
        d = {"low": self.low.tolist(), "high": self.high.tolist()}
        if self.relative:
            d["offset_index"] = self.offset_index.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ActionScaler:
        return cls(d["low"], d["high"], d.get("offset_index"))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ActionScaler) and self.to_dict() == other.to_dict()
