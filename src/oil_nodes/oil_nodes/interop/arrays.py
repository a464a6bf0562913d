"""The plain-array exchange between oil and the interop venv's writers and readers.

Both directions pass a directory of .npy files and a ``job.json``, so the
scripts that run in the interop venv (lerobot_io.py, minari_io.py) need only
NumPy and their library, never oil (whose NumPy, torch and ROS wheels that
venv does not have):

  export: job.json names the oil dataset's own .npy files (read one episode
          at a time with plain reads), the episode table, names, limits, fps, task.
  import: the reader writes observations.npy, actions.npy, rewards.npy,
          terminals.npy, timeouts.npy, frames/<camera>.npy (written row by row
          into a preallocated map, one episode at a time) and episodes.json
          (length and per-episode fields of each episode); oil then checks them
          against the task spec and writes the dataset.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

VECTORS = ("observations", "actions", "rewards", "terminals", "timeouts")
DTYPES = {"observations": np.float64, "actions": np.float64, "rewards": np.float64,
          "terminals": np.bool_, "timeouts": np.bool_}


PEAK_LINE = "oil-interop peak resident kB:"


def report_peak() -> None:
    """Print this process's peak resident memory (VmHWM: this program's own, unlike ru_maxrss,
    which keeps the forking parent's size from before the exec) for oil_nodes.interop to read."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            print(PEAK_LINE, line.split()[1], flush=True)


def read_job(path: str | Path) -> dict:
    return json.loads(Path(path).read_text())


class NpyRows:
    """Row ranges of a .npy file, read with plain reads: pages read through a memory map
    count as this process's memory until the kernel drops them, so an export of a large
    dataset would hold all of it; read this way it holds one episode."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        with open(self.path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read_header(f)
            self.offset = f.tell()
        if fortran:
            raise ValueError(f"{self.path}: Fortran-ordered array")
        self.shape, self.dtype = shape, dtype
        self.row_items = int(np.prod(shape[1:], dtype=np.int64))

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows: slice) -> np.ndarray:
        start, stop, step = rows.indices(self.shape[0])
        if step != 1:
            raise IndexError("contiguous row ranges only")
        count = max(stop - start, 0) * self.row_items
        with open(self.path, "rb") as f:
            data = np.fromfile(f, self.dtype, count, offset=self.offset + start * self.row_items * self.dtype.itemsize)
        return data.reshape(-1, *self.shape[1:])


def open_arrays(job: dict) -> dict[str, NpyRows]:
    """The export job's arrays (``job["arrays"]``: {name: .npy path}), read an episode at a time."""
    return {name: NpyRows(p) for name, p in job["arrays"].items()}


class ImportWriter:
    """Writes what an import reader found, episode by episode, into preallocated
    .npy maps of the total length (known from the source's metadata)."""

    def __init__(self, out: str | Path, total: int, obs_dim: int, action_dim: int,
                 cameras: dict[str, tuple[tuple[int, ...], str]]):
        self.out = Path(out)
        (self.out / "frames").mkdir(parents=True, exist_ok=True)
        dims = {"observations": (obs_dim,), "actions": (action_dim,)}
        self.arrays = {name: np.lib.format.open_memmap(self.out / f"{name}.npy", "w+", DTYPES[name],
                                                       (total, *dims.get(name, ())))
                       for name in VECTORS}
        self.frames = {name: np.lib.format.open_memmap(self.out / "frames" / f"{name}.npy", "w+", dtype,
                                                       (total, *shape))
                       for name, (shape, dtype) in cameras.items()}
        self.total, self.row, self.episodes = total, 0, []

    def add(self, vectors: dict[str, np.ndarray], frames: dict[str, np.ndarray], fields: dict) -> None:
        n = len(vectors["rewards"])
        if self.row + n > self.total:
            raise ValueError(f"episode {len(self.episodes)}: {n} steps overrun the {self.total} the source declares")
        for name in VECTORS:
            self.arrays[name][self.row:self.row + n] = vectors[name]
        for name, f in frames.items():
            self.frames[name][self.row:self.row + n] = f
        self.row += n
        self.episodes.append({"length": n, "fields": fields})

    def close(self, info: dict) -> None:
        if self.row != self.total:
            raise ValueError(f"the source declares {self.total} steps, its episodes hold {self.row}")
        for a in (*self.arrays.values(), *self.frames.values()):
            a.flush()
        (self.out / "episodes.json").write_text(json.dumps({"episodes": self.episodes, "info": info}))
