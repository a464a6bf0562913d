"""The dataset: episodes of (observation, action, reward, done), on disk.

Format ``oil-dataset`` version 2, a directory (by convention ``*.oilds``):

  meta.json          format, version, id, the task spec, the episode table
                     (start, length, label, return, source, seed, outcome,
                     bag), provenance (every source file with its sha256 and
                     message counts per topic), the ingest report, and
                     per-dimension statistics for normalisation
  observations.npy   float64 [N, obs_dim], in the spec's observation order
  actions.npy        float64 [N, action_dim], in the spec's action order
  rewards.npy        float64 [N]
  terminals.npy      bool [N]: the task ended the episode after this step
  timeouts.npy       bool [N]: the episode was cut after this step (time
                     limit, end of log) without the task ending it
  stale.npy          bool [N]: an observation topic was older than its
                     max_age_s at this sample (kept only with on_stale: keep)
  timestamps.npy     int64 [N]: sample time, nanoseconds
  frames/<camera>.npy  one per camera of the spec (version 2): uint8
                     [N, height, width, C] (C = 3 RGB or 1 mono), uint16
                     millimetres for depth; row i is the frame transition i
                     saw. meta.json's ``cameras`` lists them (name, file,
                     shape, dtype, sha256 of the data).

Version 1 is version 2 without cameras (``frames/`` and ``cameras``); it
still loads. Frame files are written in blocks with plain writes while the
bags are read (oil_nodes.frames), never held whole in memory, and their
header is written last, so a dataset of any size is ingested in bounded
memory; loading maps them, and training reads the rows it samples.

Arrays are plain .npy files, so ``Dataset.load`` maps them into memory
without copying or reading them whole, and any tool that reads NumPy reads
them. A dataset is written under a temporary name beside its destination and
renamed into place: a failed write leaves nothing under the final name, and
the next write removes what a killed one left (``recover_interrupted_write``).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from oil_nodes.atomic import remove_stale, replace_dir, stale_siblings, write_error
from oil_nodes.spec import TaskSpec

if TYPE_CHECKING:  # for the annotation only: write_dataset imports it when it runs
    from oil_nodes.frames import NpyAppender

FORMAT = "oil-dataset"
VERSION = 2
READS_VERSIONS = (1, 2)
ARRAYS = {
    "observations": np.float64,
    "actions": np.float64,
    "rewards": np.float64,
    "terminals": np.bool_,
    "timeouts": np.bool_,
    "stale": np.bool_,
    "timestamps": np.int64,
}


class DatasetError(ValueError):
    """A dataset is missing, of another format or version, or inconsistent."""


@dataclass(frozen=True)
class EpisodeInfo:
    index: int
    start: int  # first transition
    length: int
    label: str  # "expert" or "unlabelled"
    episode_return: float  # sum of the rewards of its transitions
    outcome: str  # "terminated", "truncated", "timeout", "stopped", "unterminated" or "" (not known)
    source: str = ""  # who acted, from the episode marker
    seed: int = -1
    bag: str = ""  # the bag it came from

    @property
    def stop(self) -> int:
        return self.start + self.length


@dataclass(frozen=True)
class Episode:
    info: EpisodeInfo
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray

    def __len__(self) -> int:
        return self.info.length


def _stats(x: np.ndarray) -> dict[str, list[float]]:
    if len(x) == 0:
        return {"mean": [], "std": [], "min": [], "max": []}
    return {"mean": x.mean(0).tolist(), "std": x.std(0).tolist(), "min": x.min(0).tolist(), "max": x.max(0).tolist()}


def statistics(observations: np.ndarray, actions: np.ndarray) -> dict[str, Any]:
    return {"observations": _stats(observations), "actions": _stats(actions)}


def write_dataset(path: str | Path, spec: TaskSpec, arrays: dict[str, np.ndarray], episodes: Sequence[EpisodeInfo],
                  provenance: list[dict] | None = None, report: dict | None = None,
                  frames: Mapping[str, np.ndarray | NpyAppender] | None = None) -> Path:
    """Write a dataset directory atomically; returns its path. ``frames`` gives
    each camera's frames: an array, or a finished frame file (oil_nodes.frames,
    moved into the dataset, so it must be on the same file system)."""
    from oil_nodes.frames import NpyAppender

    path = Path(path)
    frames = dict(frames or {})
    n = len(arrays["observations"])
    for name in ARRAYS:
        if name not in arrays:
            raise DatasetError(f"dataset {path}: array {name} missing")
        if len(arrays[name]) != n:
            raise DatasetError(f"dataset {path}: {name} has {len(arrays[name])} rows, observations {n}")
    if sum(e.length for e in episodes) != n:
        raise DatasetError(f"dataset {path}: episodes cover {sum(e.length for e in episodes)} of {n} transitions")
    if set(frames) != {c.name for c in spec.cameras}:
        raise DatasetError(f"dataset {path}: frames for {sorted(frames)}, the spec's cameras are "
                           f"{sorted(c.name for c in spec.cameras)}")
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        recover_interrupted_write(path)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    except OSError as exc:
        raise DatasetError(write_error(path, exc, "dataset")) from None
    try:
        digest = hashlib.sha256()
        for name, dtype in ARRAYS.items():
            a = np.ascontiguousarray(arrays[name], dtype=dtype)
            np.save(tmp / f"{name}.npy", a)
            digest.update(name.encode())
            digest.update(memoryview(a).cast("B"))  # hashed in place, not copied
        cameras = []
        if spec.cameras:
            (tmp / "frames").mkdir()
        for cam in spec.cameras:
            given = frames[cam.name]
            target = tmp / "frames" / f"{cam.name}.npy"
            if isinstance(given, NpyAppender):
                given.close()
                if (given.rows, given.row_shape, given.dtype) != (n, cam.shape, cam.dtype):
                    raise DatasetError(f"dataset {path}: camera {cam.name}: {given.rows} frames of "
                                       f"{given.row_shape} {given.dtype}, expected {n} of {cam.shape} {cam.dtype}")
                os.replace(given.path, target)
                written = given
            else:
                a = np.asarray(given)
                if a.shape != (n, *cam.shape) or a.dtype != cam.dtype:
                    raise DatasetError(f"dataset {path}: camera {cam.name}: frames {a.shape} {a.dtype}, "
                                       f"expected {(n, *cam.shape)} {cam.dtype}")
                written = NpyAppender(target, cam.shape, cam.dtype)
                written.write(a)
                written.close()
            digest.update(f"frames/{cam.name}".encode())
            digest.update(written.sha256.encode())
            cameras.append({"name": cam.name, "file": f"frames/{cam.name}.npy", "shape": list(cam.shape),
                            "dtype": cam.dtype.name, "sha256": written.sha256})
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "id": digest.hexdigest()[:16],
            "sha256": digest.hexdigest(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "task": spec.task,
            "spec": spec.to_dict(),
            "observation_names": spec.observation_names(),
            "action_names": spec.action.names(),
            "transitions": n,
            "episodes": [dict(e.__dict__) for e in episodes],
            "cameras": cameras,
            "stats": statistics(arrays["observations"], arrays["actions"]),
            "provenance": provenance or [],
            "report": report or {},
        }
        # Compact: json's C encoder only runs without indent (5x faster on 800 episodes).
        (tmp / "meta.json").write_text(json.dumps(meta) + "\n")
        replace_dir(tmp, path)
    except OSError as exc:  # a full disk, a size limit: nothing under the final name
        shutil.rmtree(tmp, ignore_errors=True)
        raise DatasetError(write_error(path, exc, "dataset")) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def recover_interrupted_write(path: str | Path) -> None:
    """Undo what a writer of ``path`` killed mid-write left: its half-written
    ``.partial-<pid>`` folders are removed; an ``.old-<pid>`` one (the previous
    dataset, moved aside for the instant between two renames) is put back if
    nothing took its place, else removed."""
    path = Path(path)
    remove_stale(path, "partial")
    for old in stale_siblings(path, "old"):
        if not path.exists():
            os.replace(old, path)
        else:
            shutil.rmtree(old, ignore_errors=True)


class Dataset:
    """A dataset on disk; arrays are memory-mapped (read-only) by default."""

    def __init__(self, path: Path, meta: dict, arrays: dict[str, np.ndarray],
                 frames: Mapping[str, Any] | None = None):
        self.path = path
        self.meta = meta
        self.spec = TaskSpec.from_dict(meta["spec"], source=f"dataset {path}")
        self.episodes = [EpisodeInfo(**e) for e in meta["episodes"]]
        for name in ARRAYS:
            setattr(self, name, arrays[name])
        self._frames = dict(frames or {})

    def frames(self, name: str):
        """Camera ``name``'s frames, (N, H, W, C) of its dtype, row i for transition
        i: memory-mapped, indexed by int arrays without reading the rest."""
        if name not in self._frames:
            raise DatasetError(f"dataset {self.path}: no camera {name!r} (cameras: {sorted(self._frames) or 'none'})")
        return self._frames[name]

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    stale: np.ndarray
    timestamps: np.ndarray

    @classmethod
    def load(cls, path: str | Path, mmap: bool = True) -> Dataset:
        path = Path(path)
        meta_path = path / "meta.json"
        if not meta_path.is_file():
            raise DatasetError(f"dataset {path}: no meta.json (not an oil dataset, or not finished writing)")
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as exc:
            raise DatasetError(f"dataset {path}: meta.json is not valid JSON: {exc}") from None
        if meta.get("format") != FORMAT:
            raise DatasetError(f"dataset {path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        if meta.get("version") not in READS_VERSIONS:
            raise DatasetError(f"dataset {path}: version {meta.get('version')!r}; this oil reads versions "
                               f"{', '.join(map(str, READS_VERSIONS))}")
        arrays = {}
        for name, dtype in ARRAYS.items():
            try:
                a = np.load(path / f"{name}.npy", mmap_mode="r" if mmap else None, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise DatasetError(f"dataset {path}: cannot read {name}.npy: {exc}") from None
            if a.dtype != dtype or len(a) != meta["transitions"]:
                raise DatasetError(f"dataset {path}: {name}.npy is {a.dtype} x {len(a)}, "
                                   f"expected {np.dtype(dtype)} x {meta['transitions']}")
            arrays[name] = a
        frames = {}
        for entry in meta.get("cameras", []):
            try:
                a = np.load(path / entry["file"], mmap_mode="r" if mmap else None, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise DatasetError(f"dataset {path}: camera {entry['name']}: cannot read {entry['file']}: {exc}") from None
            want = (meta["transitions"], *entry["shape"])
            if a.shape != want or a.dtype.name != entry["dtype"]:
                raise DatasetError(f"dataset {path}: {entry['file']} is {a.dtype} {a.shape}, "
                                   f"expected {entry['dtype']} {want}")
            frames[entry["name"]] = a
        dataset = cls(path, meta, arrays, frames)
        missing = [c.name for c in dataset.spec.cameras if c.name not in frames]
        if missing:
            raise DatasetError(f"dataset {path}: no frames for camera(s) {missing} of its spec")
        return dataset

    @property
    def id(self) -> str:
        return self.meta["id"]

    @property
    def sha256(self) -> str:
        return self.meta["sha256"]

    @property
    def stats(self) -> dict:
        return self.meta["stats"]

    @property
    def report(self) -> dict:
        return self.meta["report"]

    @property
    def provenance(self) -> list[dict]:
        return self.meta["provenance"]

    def __len__(self) -> int:
        return int(self.meta["transitions"])

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def episode(self, i: int) -> Episode:
        e = self.episodes[i]
        s = slice(e.start, e.stop)
        return Episode(e, self.observations[s], self.actions[s], self.rewards[s], self.terminals[s], self.timeouts[s])

    def __iter__(self) -> Iterator[Episode]:
        return (self.episode(i) for i in range(len(self.episodes)))

    def returns(self) -> np.ndarray:
        return np.array([e.episode_return for e in self.episodes])

    def labels(self) -> list[str]:
        return [e.label for e in self.episodes]

    def holdout_episodes(self) -> list[int]:
        """The episodes ``holding_out`` left out (indices into the dataset on disk); [] for a whole dataset."""
        return list(self.meta.get("holdout_episodes", []))

    def holding_out(self, episodes: Sequence[int]) -> Dataset:
        """This dataset without ``episodes`` (indices into its episode table), in
        memory: what training sees when some episodes are kept back to rank
        policies on (``rank``'s held-out experts). Statistics are those of the
        rest; ``id`` and ``sha256`` stay those of the dataset on disk, and
        ``holdout_episodes()`` names what was left out."""
        held = sorted({int(i) for i in episodes})
        n = len(self.episodes)
        missing = [i for i in held if not 0 <= i < n]
        if missing:
            raise DatasetError(f"dataset {self.path}: held-out episodes {missing} do not exist "
                               f"(it has {n}, numbered 0 to {n - 1})")
        if not held:
            return self
        kept = [e for i, e in enumerate(self.episodes) if i not in set(held)]
        rows = np.concatenate([np.arange(e.start, e.stop) for e in kept] + [np.zeros(0, np.int64)])
        arrays = {name: np.asarray(getattr(self, name))[rows] for name in ARRAYS}
        starts = np.cumsum([0] + [e.length for e in kept])[:-1]
        meta = {**self.meta, "transitions": int(rows.size), "holdout_episodes": held,
                "episodes": [{**e.__dict__, "start": int(start)} for e, start in zip(kept, starts)],
                "stats": statistics(arrays["observations"], arrays["actions"])}
        frames = {name: RowView(f, rows) for name, f in self._frames.items()}
        return Dataset(self.path, meta, arrays, frames)

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}, task={self.spec.task!r}, episodes={len(self.episodes)}, transitions={len(self)})"


class RowView:
    """Some rows of a (memory-mapped) array, indexed like it: frames of a dataset
    holding episodes out, without copying the frames kept."""

    def __init__(self, base: Any, rows: np.ndarray):
        self.base, self.rows = base, np.asarray(rows, dtype=np.int64)
        self.shape = (len(self.rows), *base.shape[1:])
        self.dtype = base.dtype

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, index: Any) -> np.ndarray:
        return np.asarray(self.base[self.rows[index]])

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = np.asarray(self.base[self.rows])
        return out if dtype is None else out.astype(dtype)
