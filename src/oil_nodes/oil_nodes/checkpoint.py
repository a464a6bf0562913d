"""Checkpoints: one self-describing file that loads without executing code.

Format ``oil-checkpoint`` version 1: a safetensors file. Tensors:
``policy.*`` (weights), ``discriminator.*`` (DWBC), ``resume.*`` (in a
resumable checkpoint: optimisers, RNG states, everything the algorithm needs
to continue bit for bit). The safetensors metadata entry ``oil`` holds JSON:
format, version, policy id, algorithm and its config, the policy's
architecture, the observation normaliser, the action scaler, the task spec,
the dataset (id, sha256, path), training metrics, and for a resumable
checkpoint the algorithm's loop state. safetensors stores raw tensors and a
JSON header only, so loading runs no code from the file (unlike pickle, which
``torch.load`` uses). Written under a temporary name and renamed into place.

A policy of a task with cameras has its image encoder's configuration in its
architecture (``policy_config["encoder"]``: the cameras' names and shapes,
the conv widths, the keypoints); it acts on the vector and each camera's
frame, as ``oil_nodes.camera.preprocess`` makes them::

    checkpoint.act(vector, {"front": frame})          # frame: cam.shape, cam.dtype
    checkpoint.act_batch(vectors, {"front": frames})  # frames: [B, *cam.shape]
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from oil_nodes.atomic import remove_stale, write_error
from oil_nodes.learn.policy import build_policy
from oil_nodes.learn.preprocessing import ActionScaler, Normalizer
from oil_nodes.learn.vision import flat_observation
from oil_nodes.spec import TaskSpec

FORMAT = "oil-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """Not a checkpoint, of another version, or inconsistent; names the file."""


def allowed_checkpoint(path: str | Path, directories: list[str | Path], max_bytes: int, hint: str = "") -> Path:
    """``path`` if it may be loaded when anyone may ask (policy_server's ~/load takes a path
    from any node on the domain): a file inside one of ``directories`` once symlinks are
    followed, of at most ``max_bytes``; else CheckpointError naming the path (and ``hint``:
    how to allow more)."""
    given = Path(path)
    real = given.resolve()
    roots = [Path(d).resolve() for d in directories]
    if not any(real.is_relative_to(root) for root in roots):
        inside = any(given.absolute().is_relative_to(root) for root in roots)
        why = f"a symlink to {real}, outside" if inside else "outside"
        raise CheckpointError(f"checkpoint {path}: {why} the directories checkpoints load from "
                              f"({', '.join(map(str, roots))}){hint}")
    if not real.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    size = real.stat().st_size
    if size > max_bytes:
        raise CheckpointError(f"checkpoint {path}: {size} bytes, over the {max_bytes} bytes a checkpoint may have")
    return real


def _prefixed(prefix: str, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v.detach().cpu().contiguous() for k, v in tensors.items()}


def save_checkpoint(path: str | Path, algorithm: Any, dataset: Any, metrics: dict | None = None,
                    resumable: bool = False, policy_id: str | None = None, name: str | None = None) -> Path:
    """Write ``algorithm``'s policy (and discriminator, and with ``resumable``
    its whole training state) to ``path``, atomically."""
    path = Path(path)
    spec: TaskSpec = dataset.spec
    tensors = _prefixed("policy", algorithm.policy.state_dict())
    name = name or algorithm.name
    meta: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "policy_id": policy_id or f"{spec.task}-{name}-seed{algorithm.seed}-{time.strftime('%Y%m%dT%H%M%S')}",
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "algorithm": name,
        "config": algorithm.config.to_dict() if hasattr(algorithm.config, "to_dict") else dict(algorithm.config.__dict__),
        "seed": algorithm.seed,
        "policy_config": algorithm.policy.config(),
        "normalizer": algorithm.normalizer.to_dict(),
        "scaler": algorithm.scaler.to_dict(),
        "spec": spec.to_dict(),
        "dataset": {"id": getattr(dataset, "id", ""), "sha256": getattr(dataset, "sha256", ""),
                    "path": str(getattr(dataset, "path", "")),
                    "holdout_episodes": list(getattr(dataset, "meta", {}).get("holdout_episodes", []))},
        "metrics": metrics or {},
        "resumable": bool(resumable),
    }
    discriminator = getattr(algorithm, "discriminator", None)
    if discriminator is not None:
        tensors.update(_prefixed("discriminator", discriminator.state_dict()))
        meta["discriminator_config"] = discriminator.config()
    if resumable:
        state_tensors, state_meta = algorithm.state_dict()
        tensors.update(_prefixed("resume", state_tensors))
        meta["resume"] = state_meta
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale(path)  # what a killed trainer left half-written
        save_file(tensors, str(tmp), metadata={"oil": json.dumps(meta)})
        os.replace(tmp, path)
    except (OSError, SafetensorError) as exc:  # a full disk, a read-only folder
        raise CheckpointError(write_error(path, exc, "checkpoint")) from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
    return path


class Checkpoint:
    """A loaded checkpoint: ``act(obs)`` gives the deterministic action in the
    spec's units, clipped to its limits."""

    def __init__(self, path: Path, meta: dict, tensors: dict[str, torch.Tensor], device: str = "cpu"):
        self.path, self.meta, self.device = path, meta, torch.device(device)
        where = f"checkpoint {path}"
        try:
            self.spec = TaskSpec.from_dict(meta["spec"], source=where)
            self.normalizer = Normalizer.from_dict(meta["normalizer"])
            self.scaler = ActionScaler.from_dict(meta["scaler"])
            self.policy = build_policy(meta["policy_config"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{where}: bad metadata: {exc}") from None
        self.policy.load_state_dict(self._group(tensors, "policy", where))
        self.policy.to(self.device).eval()
        if self.normalizer.dim != self.spec.obs_dim or self.scaler.dim != self.spec.action_dim:
            raise CheckpointError(f"{where}: normaliser/scaler sizes {self.normalizer.dim}/{self.scaler.dim} do not "
                                  f"match the spec's observation {self.spec.obs_dim} / action {self.spec.action_dim}")
        if self.scaler.relative and self.scaler.offset_index.tolist() != self.spec.relative_index():
            raise CheckpointError(f"{where}: its actions are relative to observation entries "
                                  f"{self.scaler.offset_index.tolist()}, its spec says {self.spec.relative_index()}")
        self.tensors = tensors
        self.low = np.asarray(self.spec.action.low)
        self.high = np.asarray(self.spec.action.high)

    @staticmethod
    def _group(tensors: dict[str, torch.Tensor], prefix: str, where: str) -> dict[str, torch.Tensor]:
        group = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
        if not group:
            raise CheckpointError(f"{where}: no {prefix} tensors")
        return group

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> Checkpoint:
        path = Path(path)
        if not path.is_file():
            raise CheckpointError(f"checkpoint {path}: no such file")
        try:
            with safe_open(str(path), framework="pt") as f:
                header = f.metadata() or {}
            tensors = load_file(str(path))
        except (SafetensorError, OSError, ValueError) as exc:
            raise CheckpointError(f"checkpoint {path}: not a safetensors file ({exc}); "
                                  f"oil checkpoints never load pickled data") from None
        try:
            meta = json.loads(header["oil"])
        except (KeyError, json.JSONDecodeError):
            raise CheckpointError(f"checkpoint {path}: no oil metadata (not an oil checkpoint)") from None
        if meta.get("format") != FORMAT:
            raise CheckpointError(f"checkpoint {path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        if meta.get("version") != VERSION:
            raise CheckpointError(f"checkpoint {path}: version {meta.get('version')!r}; this oil reads {VERSION}")
        try:
            return cls(path, meta, tensors, device)
        except RuntimeError as exc:  # load_state_dict: missing or mis-shaped tensors
            raise CheckpointError(f"checkpoint {path}: weights do not fit the architecture: {exc}") from None

    # ---- facts ------------------------------------------------------------------

    @property
    def policy_id(self) -> str:
        return self.meta["policy_id"]

    @property
    def algorithm(self) -> str:
        return self.meta["algorithm"]

    @property
    def metrics(self) -> dict:
        return self.meta["metrics"]

    @property
    def holdout_episodes(self) -> list[int]:
        """The dataset's episodes its training left out (indices into the dataset's episode table)."""
        return [int(i) for i in self.meta.get("dataset", {}).get("holdout_episodes", [])]

    @property
    def resumable(self) -> bool:
        return bool(self.meta.get("resumable"))

    def resume_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        if not self.resumable:
            raise CheckpointError(f"checkpoint {self.path}: not resumable (a final checkpoint)")
        return {k[len("resume."):]: v for k, v in self.tensors.items() if k.startswith("resume.")}, self.meta["resume"]

    def discriminator_tensors(self) -> dict[str, torch.Tensor]:
        return {k[len("discriminator."):]: v for k, v in self.tensors.items() if k.startswith("discriminator.")}

    # ---- acting -------------------------------------------------------------------

    @property
    def cameras(self) -> list[str]:
        """The cameras the policy sees (their frames go beside the vector), in spec order."""
        return [c.name for c in self.spec.cameras]

    def normalized(self, obs: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> torch.Tensor:
        """What the policy takes: the normalised vector, with each camera's pixels after it."""
        x = torch.as_tensor(self.normalizer.normalize(np.asarray(obs, dtype=np.float64)),
                            dtype=torch.float32, device=self.device)
        encoder = getattr(self.policy, "encoder", None)
        if encoder is None:
            if frames:
                raise ValueError(f"checkpoint {self.path}: the policy sees no camera, frames given for {sorted(frames)}")
            return x
        try:
            return flat_observation(x, frames or {}, encoder.config)
        except ValueError as exc:
            raise ValueError(f"checkpoint {self.path}: {exc}") from None

    def act_batch(self, obs: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """[B, obs_dim] (and each camera's [B, H, W, C] frames) -> [B, action_dim]
        deterministic actions within the limits."""
        with torch.no_grad():
            unit = self.policy.act(self.normalized(obs, frames)).double().cpu().numpy()
        return np.clip(self.scaler.from_unit(unit, obs), self.low, self.high)

    def act(self, obs: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """One observation vector (and {camera: frame}) -> the action."""
        return self.act_batch(np.asarray(obs, dtype=np.float64).reshape(1, -1), frames)[0]

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """log pi(a|s) of spec-unit actions, [B]."""
        with torch.no_grad():
            unit = torch.as_tensor(self.scaler.to_unit(np.asarray(actions, dtype=np.float64), obs),
                                   dtype=torch.float32, device=self.device)
            return self.policy.log_prob(self.normalized(obs, frames), unit).double().cpu().numpy()
