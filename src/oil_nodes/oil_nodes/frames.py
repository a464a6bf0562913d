"""Camera frames on disk, and the ingest of camera topics, in bounded memory.

A camera bag is mostly its frames (a 640x480 JPEG is ~50 kB, 30 of them a
second), so ingest never holds a camera's messages or frames for a whole bag:

  * While the bag is read, each camera's raw messages go in small jobs to a
    thread pool (OpenCV releases the GIL while it decodes, so the cores work
    in parallel); at most ``IN_FLIGHT`` jobs wait at a time, so memory holds
    a few hundred raw messages, not the bag. Each decoded frame (already the
    spec's size: 84x84x3 is 21 kB) is appended to a per-bag scratch file with
    plain writes, in arrival order, beside the dataset being written.
  * Alignment needs only the frames' times. When the bag's samples are known,
    each sample's frame is copied from the scratch file to the dataset's
    frame file for that camera, in blocks, again with plain reads and writes.

Plain writes, not a memory map: the pages of a written map count as the
process's memory until the kernel writes them back, and reading a map back
keeps them resident; files written and read in blocks keep the process's
memory bounded by the block, whatever the bag's size.
"""

from __future__ import annotations

import hashlib
import os
import struct
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from oil_nodes.bagio import header_stamp_ns
from oil_nodes.camera import CameraSpec, FrameError, decode

JOB = 16  # messages decoded per job
IN_FLIGHT = 4  # jobs per worker waiting or running, per camera: bounds the raw bytes held
COPY_BLOCK = 256  # frames copied per read when gathering a dataset's frames
_NPY_HEADER = 128  # bytes reserved for the .npy header of a file whose length is known only at its end


def npy_header(shape: tuple[int, ...], dtype: np.dtype) -> bytes:
    """A .npy version 1.0 header of exactly ``_NPY_HEADER`` bytes (NumPy's format:
    magic, version, header length, the dict padded with spaces and a newline)."""
    descr, shape_ = np.lib.format.dtype_to_descr(np.dtype(dtype)), tuple(int(s) for s in shape)
    text = f"{{'descr': {descr!r}, 'fortran_order': False, 'shape': {shape_!r}, }}"
    room = _NPY_HEADER - 10
    if len(text) + 1 > room:
        raise ValueError(f"shape {shape} does not fit a {_NPY_HEADER}-byte .npy header")
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", room) + (text.ljust(room - 1) + "\n").encode("latin1")


class NpyAppender:
    """Rows appended to a .npy file whose final length is unknown until it is
    closed; the header is written last. Tracks the data's sha256."""

    def __init__(self, path: Path, row_shape: tuple[int, ...], dtype):
        self.path, self.row_shape, self.dtype = Path(path), tuple(row_shape), np.dtype(dtype)
        self.file = open(self.path, "wb")
        self.file.write(b"\0" * _NPY_HEADER)
        self.rows = 0
        self.digest = hashlib.sha256()

    def write(self, block: np.ndarray) -> None:
        block = np.ascontiguousarray(block, dtype=self.dtype)
        if block.shape[1:] != self.row_shape:
            raise ValueError(f"{self.path.name}: rows of shape {block.shape[1:]}, expected {self.row_shape}")
        data = memoryview(block).cast("B")
        self.file.write(data)
        self.digest.update(data)
        self.rows += len(block)

    def close(self) -> NpyAppender:
        if not self.file.closed:
            self.file.seek(0)
            self.file.write(npy_header((self.rows, *self.row_shape), self.dtype))
            self.file.close()
        return self

    @property
    def sha256(self) -> str:
        return self.digest.hexdigest()


class RowReader:
    """Rows of a .npy file read by index in blocks, with plain reads (see the module docstring)."""

    def __init__(self, path: Path):
        self.file = open(path, "rb")
        version = np.lib.format.read_magic(self.file)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read_header(self.file)
        self.offset, self.row_shape, self.dtype = self.file.tell(), tuple(shape[1:]), dtype
        self.row_bytes = int(np.prod(self.row_shape, dtype=np.int64)) * dtype.itemsize

    def read(self, rows: np.ndarray) -> np.ndarray:
        out = np.empty((len(rows), *self.row_shape), self.dtype)
        if not len(rows):
            return out
        lo, hi = int(rows.min()), int(rows.max()) + 1
        if hi - lo <= 4 * len(rows):  # nearly contiguous (the usual case): one read
            self.file.seek(self.offset + lo * self.row_bytes)
            span = np.fromfile(self.file, dtype=self.dtype, count=(hi - lo) * self.row_bytes // self.dtype.itemsize)
            out[:] = span.reshape(hi - lo, *self.row_shape)[rows - lo]
            return out
        for i, r in enumerate(rows):
            self.file.seek(self.offset + int(r) * self.row_bytes)
            out[i] = np.frombuffer(self.file.read(self.row_bytes), self.dtype).reshape(self.row_shape)
        return out

    def close(self) -> None:
        self.file.close()


@dataclass
class CameraStream:
    """One camera of one bag after reading: frame times (sorted) and where each frame is in the scratch file."""

    cam: CameraSpec
    times: np.ndarray  # ns, sorted
    rows: np.ndarray  # row of each (sorted) frame in ``path``
    path: Path
    source: tuple[int, int]  # the source images' height, width
    stats: dict = field(default_factory=dict)


class CameraBuffer:
    """Raw messages of one camera in, decoded frames out to a scratch file, decoded on ``pool``."""

    def __init__(self, cam: CameraSpec, typestore, pool: ThreadPoolExecutor, workers: int, scratch: Path,
                 fail: Callable[[str], Exception]):
        self.cam, self.typestore, self.pool, self.fail = cam, typestore, pool, fail
        self.max_pending = max(2, IN_FLIGHT * workers)
        self.writer = NpyAppender(scratch, cam.shape, cam.dtype)
        self.pending: deque[tuple[int, list[int], Future]] = deque()
        self.queued: tuple[list[int], list[bytes]] = ([], [])
        self.count = 0  # messages submitted
        self.log_times: list[np.ndarray] = []
        self.stamps: list[np.ndarray] = []
        self.source: tuple[int, int] | None = None
        self.decode_s = 0.0

    def add(self, log_times, raws) -> None:
        times, queued = self.queued
        times += log_times
        queued += raws
        while len(queued) >= JOB:
            self._submit(times[:JOB], queued[:JOB])
            del times[:JOB], queued[:JOB]

    def _submit(self, log_times: list[int], raws: list[bytes]) -> None:
        self.pending.append((self.count, list(log_times), self.pool.submit(self._decode, self.count, list(raws))))
        self.count += len(raws)
        while len(self.pending) > self.max_pending:
            self._collect()

    def _decode(self, first: int, raws: list[bytes]):
        start = time.perf_counter()
        frames = np.empty((len(raws), *self.cam.shape), self.cam.dtype)
        sizes = np.empty((len(raws), 2), np.int64)
        stamps = np.empty(len(raws), np.int64)
        for i, raw in enumerate(raws):
            try:
                msg = self.typestore.deserialize_cdr(raw, self.cam.type)
            except Exception as exc:  # rosbags raises several types for corrupt messages
                raise self.fail(f"camera {self.cam.name}: topic {self.cam.topic}: message {first + i} is corrupt "
                                f"({type(exc).__name__}: {exc})") from None
            try:
                frames[i], sizes[i] = decode(self.cam, msg)
            except FrameError as exc:
                raise self.fail(f"camera {self.cam.name}: message {first + i}: {exc}") from None
            stamps[i] = header_stamp_ns(raw)
        return frames, sizes, stamps, time.perf_counter() - start

    def _collect(self) -> None:
        first, log_times, future = self.pending.popleft()
        frames, sizes, stamps, seconds = future.result()
        if self.source is None:
            self.source = (int(sizes[0, 0]), int(sizes[0, 1]))
        other = np.flatnonzero((sizes[:, 0] != self.source[0]) | (sizes[:, 1] != self.source[1]))
        if len(other):
            k = int(other[0])
            raise self.fail(f"camera {self.cam.name}: topic {self.cam.topic}: message {first + k} is "
                            f"{sizes[k, 0]}x{sizes[k, 1]}, the camera's earlier images {self.source[0]}x"
                            f"{self.source[1]}; a camera that changes size mid-recording is refused (crop and "
                            f"resize would mean other pixels)")
        self.writer.write(frames)
        self.log_times.append(np.asarray(log_times, np.int64))
        self.stamps.append(stamps)
        self.decode_s += seconds

    def result(self) -> CameraStream:
        times, queued = self.queued
        if queued:
            self._submit(times, queued)
            self.queued = ([], [])
        while self.pending:
            self._collect()
        self.writer.close()
        if not self.writer.rows:
            raise self.fail(f"camera {self.cam.name}: topic {self.cam.topic} has no messages")
        log_times, stamps = np.concatenate(self.log_times), np.concatenate(self.stamps)
        times = np.where(stamps == 0, log_times, stamps)  # a zero stamp: the driver set none
        out_of_order = int(np.sum(np.diff(times) < 0))
        order = np.argsort(times, kind="stable")
        times_sorted = times[order]
        dup = np.zeros(len(order), bool)
        dup[1:] = times_sorted[1:] == times_sorted[:-1]  # two frames of one instant: the first is kept
        order, times_sorted = order[~dup], times_sorted[~dup]
        stats = frame_stats(self.cam, times_sorted, (log_times - times)[order])
        stats.update(frames=int(self.writer.rows), out_of_order=out_of_order, duplicates=int(dup.sum()),
                     decode_s=round(self.decode_s, 3),
                     decode_ms_per_frame=round(1e3 * self.decode_s / self.writer.rows, 3),
                     source=f"{self.source[0]}x{self.source[1]}")
        return CameraStream(self.cam, times_sorted, order.astype(np.int64), self.writer.path, self.source, stats)


def frame_stats(cam: CameraSpec, times: np.ndarray, latency_ns: np.ndarray) -> dict:
    """Rate, frames dropped (gaps of more than 1.5 of the camera's periods,
    counted in periods) and late frames (logged more than max_age_s after their stamp)."""
    d = np.diff(times)
    d = d[d > 0]
    measured = float(1e9 / np.median(d)) if len(d) else float("nan")
    expected = cam.rate_hz or measured
    dropped = 0
    if len(d) and np.isfinite(expected):
        period = 1e9 / expected
        gaps = d[d > 1.5 * period]
        dropped = int(np.sum(np.rint(gaps / period) - 1))
    late = int(np.sum(latency_ns > cam.max_age_s * 1e9)) if cam.max_age_s is not None else 0
    return {"rate_hz": round(measured, 3) if np.isfinite(measured) else None, "expected_rate_hz": cam.rate_hz,
            "dropped": dropped, "late": late}


def decode_pool(workers: int | None = None) -> tuple[ThreadPoolExecutor, int]:
    workers = workers or os.cpu_count() or 1
    return ThreadPoolExecutor(max_workers=workers, thread_name_prefix="oil-decode"), workers


class FrameGatherer:
    """A dataset's frame file per camera, filled episode by episode from the bags' scratch files."""

    def __init__(self, cameras: tuple[CameraSpec, ...], folder: Path):
        self.writers = {c.name: NpyAppender(folder / f"{c.name}.npy", c.shape, c.dtype) for c in cameras}

    def add(self, stream: CameraStream, reader: RowReader, rows: np.ndarray) -> None:
        """Append the frames of ``rows`` (indices into ``stream``'s sorted frames)."""
        writer = self.writers[stream.cam.name]
        for start in range(0, len(rows), COPY_BLOCK):
            writer.write(reader.read(stream.rows[rows[start:start + COPY_BLOCK]]))

    def close(self) -> dict[str, NpyAppender]:
        return {name: w.close() for name, w in self.writers.items()}
