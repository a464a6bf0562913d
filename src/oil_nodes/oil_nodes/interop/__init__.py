"""Datasets in and out of oil: LeRobot v3 and Minari, through their own libraries.

    export_dataset("d.oilds", "lerobot", "out/d_lerobot")      # or "minari"
    import_dataset("out/d_lerobot", "lerobot", "spec.yaml", "d2.oilds", expert_episodes=[0, 3])

Both libraries run in a venv of their own, .venv-lerobot (``make setup-interop``):
lerobot 0.4.x, the newest for this Python 3.11, pins NumPy, torch and OpenCV
below the main venv's, and Minari's storage needs pyarrow, which the main venv
lacks. So this module prepares plain arrays and a job (arrays.py) and runs
lerobot_io.py or minari_io.py with that venv's Python; they read the dataset's
own .npy files one episode at a time (plain reads), and write through
``LeRobotDataset.create/add_frame/save_episode/finalize`` and
``minari.create_dataset_from_buffers``. Output is written under a temporary
name beside its destination and renamed into place; an import is checked
against the task spec and written with ``write_dataset`` (atomic too).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from oil_nodes.atomic import replace_dir
from oil_nodes.dataset import Dataset, EpisodeInfo, write_dataset
from oil_nodes.interop.arrays import PEAK_LINE
from oil_nodes.spec import TaskSpec

FORMATS = ("lerobot", "minari")
HERE = Path(__file__).resolve().parent
REPO = HERE.parents[3]
# The venv the interop scripts run in; OIL_INTEROP_PYTHON names another interpreter.
DEFAULT_PYTHON = REPO / ".venv-lerobot" / "bin" / "python"
SETUP_HINT = "build it with `make setup-interop` (scripts/setup.sh --interop)"


class InteropError(ValueError):
    """An export or import cannot be done; the message names the file, field or episode."""


def interop_python() -> Path:
    python = Path(os.environ.get("OIL_INTEROP_PYTHON") or DEFAULT_PYTHON)
    if not python.is_file():
        raise InteropError(f"the LeRobot/Minari venv's python {python} does not exist: {SETUP_HINT}")
    return python


# The last script run's peak resident memory, bytes (benchmarks/export_bench.py reports it).
last_peak_rss = 0


def _run(script: str, what: str, job: dict, work: Path) -> None:
    global last_peak_rss
    job_path = work / "job.json"
    job_path.write_text(json.dumps(job))
    with open(work / "log", "w+") as log:
        proc = subprocess.Popen([str(interop_python()), str(HERE / script), what, str(job_path)],
                                stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONNOUSERSITE": "1"})
        try:
            proc.wait()
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        log.seek(0)
        lines = log.read().strip().splitlines()
        if proc.returncode != 0:
            tail = "\n".join(lines[-15:])
            raise InteropError(f"{script} {what} failed (exit {proc.returncode}):\n{tail}")
        peaks = [int(line.split()[-1]) for line in lines if line.startswith(PEAK_LINE)]
        last_peak_rss = peaks[-1] * 1024 if peaks else 0


def observation_bounds(spec: TaskSpec) -> tuple[np.ndarray, np.ndarray]:
    """The observation vector's bounds in vector order: the spec's clip limits, infinite elsewhere."""
    if not spec.observation:
        return np.empty(0), np.empty(0)
    lo, hi = (np.concatenate(parts) for parts in zip(*(s.bounds() for s in spec.observation)))
    return (lo[list(spec.order)], hi[list(spec.order)]) if spec.order else (lo, hi)


# SVT-AV1 (LeRobot's default video codec) dies of SIGFPE on frames narrower than this (PyAV 15.1,
# measured); narrower cameras are encoded with H.264, which LeRobot also reads.
SVTAV1_MIN_WIDTH = 32


def video_codec(spec: TaskSpec) -> str:
    """The codec LeRobot encodes the spec's cameras with: its default, libsvtav1, where every camera is wide
    enough for it, else h264. Both need even sizes (yuv420p)."""
    for cam in spec.cameras:
        if cam.height % 2 or cam.width % 2:
            raise InteropError(f"camera {cam.name}: {cam.height}x{cam.width} frames; LeRobot's video (yuv420p) "
                               f"needs even sizes: export with images instead (--images)")
        if cam.channels == "depth":
            raise InteropError(f"camera {cam.name}: depth frames (uint16); LeRobot stores 8-bit images only")
    return "libsvtav1" if all(c.width >= SVTAV1_MIN_WIDTH for c in spec.cameras) else "h264"


def _partial(out: Path) -> Path:
    return out.with_name(f".{out.name}.partial-{os.getpid()}")


def export_dataset(dataset: str | Path, fmt: str, out: str | Path, video: bool = True,
                   dataset_id: str | None = None) -> Path:
    """Write oil dataset ``dataset`` as a LeRobot v3 dataset (directory ``out``) or a Minari dataset
    (``out`` is then a Minari datasets root holding ``dataset_id``, by default ``<task>-v0``).
    ``video``: LeRobot cameras as video (AV1, as LeRobot encodes), else PNG images."""
    if fmt not in FORMATS:
        raise InteropError(f"format {fmt!r}: one of {', '.join(FORMATS)}")
    ds = Dataset.load(dataset)
    spec, out = ds.spec, Path(out).absolute()  # Minari joins a relative root onto itself when it sizes a dataset
    if float(spec.rate_hz) != int(spec.rate_hz):
        raise InteropError(f"dataset {ds.path}: rate_hz {spec.rate_hz} is not a whole number; "
                           f"LeRobot and oil's export need an integer fps")
    lo, hi = observation_bounds(spec)
    job = {
        "arrays": {name: str(ds.path / f"{name}.npy") for name in ("observations", "actions", "rewards",
                                                                    "terminals", "timeouts")},
        "cameras": [{**c, "file": str(ds.path / c["file"])} for c in ds.meta.get("cameras", [])],
        "episodes": [dict(e.__dict__) for e in ds.episodes],
        "observation_names": spec.observation_names(), "action_names": spec.action.names(),
        "observation_low": lo.tolist(), "observation_high": hi.tolist(),
        "action_low": list(spec.action.low) or [-np.inf] * spec.action_dim,
        "action_high": list(spec.action.high) or [np.inf] * spec.action_dim,
        "fps": int(spec.rate_hz), "task": spec.task,
        "description": (spec.description or spec.task).strip(), "spec_yaml": spec.to_yaml(),
        "oil_dataset_id": ds.id, "video": bool(video and spec.cameras),
        "vcodec": video_codec(spec) if video and fmt == "lerobot" else None,
        "dataset_id": dataset_id or f"{spec.task.replace('_', '-')}-v0",
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = _partial(out)
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        with tempfile.TemporaryDirectory(prefix="oil_export_") as work:
            job["out"] = str(tmp)
            _run(f"{fmt}_io.py", "export", job, Path(work))
        replace_dir(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _labels(fields: list[dict], expert_episodes: Sequence[int] | None, label_field: str, default: str,
            source: Path) -> list[str]:
    n = len(fields)
    if expert_episodes is not None:
        bad = [i for i in expert_episodes if not 0 <= i < n]
        if bad:
            raise InteropError(f"{source}: expert episodes {bad} do not exist (it has {n}, numbered 0 to {n - 1})")
        return ["expert" if i in set(expert_episodes) else "unlabelled" for i in range(n)]
    labels = []
    for i, f in enumerate(fields):
        value = f.get(label_field)
        if value is None:
            labels.append(default)
        elif isinstance(value, (bool, np.bool_)):
            labels.append("expert" if value else "unlabelled")
        elif value in ("expert", "unlabelled"):
            labels.append(str(value))
        else:
            raise InteropError(f"{source}: episode {i}: field {label_field!r} is {value!r}; "
                               f"expected 'expert', 'unlabelled' or a bool")
    return labels


def import_dataset(source: str | Path, fmt: str, spec: TaskSpec | str | Path, out: str | Path,
                   expert_episodes: Sequence[int] | None = None, label_field: str = "label") -> Dataset:
    """Make an oil dataset ``out`` from LeRobot dataset directory or Minari dataset ``source``, whose
    vectors the task ``spec`` describes (same observation and action dimensions and names, fps and
    cameras). Labels: ``expert_episodes`` (indices) are expert and the rest unlabelled; without it, each
    episode's ``label_field`` (oil's exports write ``label``), else the spec's default label."""
    if fmt not in FORMATS:
        raise InteropError(f"format {fmt!r}: one of {', '.join(FORMATS)}")
    spec = spec if isinstance(spec, TaskSpec) else TaskSpec.load(spec)
    source, out = Path(source).absolute(), Path(out)
    if not source.exists():
        raise InteropError(f"{fmt} source {source} does not exist")
    out.parent.mkdir(parents=True, exist_ok=True)
    # Beside the output: the frame files are moved into the dataset, not copied.
    with tempfile.TemporaryDirectory(prefix=f".{out.name}.import-", dir=out.parent) as work:
        work = Path(work)
        job = {"source": str(source), "out": str(work / "arrays"),
               "cameras": [{"name": c.name, "shape": list(c.shape), "dtype": c.dtype.name} for c in spec.cameras],
               "observation_names": spec.observation_names(), "action_names": spec.action.names(),
               "label_field": label_field}
        _run(f"{fmt}_io.py", "import", job, work)
        return _write_import(work / "arrays", source, fmt, spec, out, expert_episodes, label_field)


def _write_import(arrays_dir: Path, source: Path, fmt: str, spec: TaskSpec, out: Path,
                  expert_episodes: Sequence[int] | None, label_field: str) -> Dataset:
    found = json.loads((arrays_dir / "episodes.json").read_text())
    info, eps = found["info"], found["episodes"]
    arrays = {name: np.load(arrays_dir / f"{name}.npy", mmap_mode="r")
              for name in ("observations", "actions", "rewards", "terminals", "timeouts")}
    n = len(arrays["rewards"])
    where = f"{fmt} source {source}"
    for what, dim, names, theirs in (("observation", spec.obs_dim, spec.observation_names(), info.get("observation_names")),
                                     ("action", spec.action_dim, spec.action.names(), info.get("action_names"))):
        got = arrays[f"{what}s"].shape[1]
        if got != dim:
            raise InteropError(f"{where}: {what} has {got} dimensions, spec {spec.task}'s {what} has {dim} ({names})")
        if theirs is not None and list(theirs) != list(names):
            raise InteropError(f"{where}: {what} names {list(theirs)}, spec {spec.task}'s are {names}")
    if info.get("fps") is not None and float(info["fps"]) != float(spec.rate_hz):
        raise InteropError(f"{where}: {info['fps']} fps, spec {spec.task}'s rate_hz is {spec.rate_hz}")
    frames = {}
    for cam in spec.cameras:
        path = arrays_dir / "frames" / f"{cam.name}.npy"
        if not path.is_file():
            raise InteropError(f"{where}: no frames for camera {cam.name} of spec {spec.task}")
        frames[cam.name] = np.load(path, mmap_mode="r")
        if frames[cam.name].shape[1:] != cam.shape or frames[cam.name].dtype != cam.dtype:
            raise InteropError(f"{where}: camera {cam.name}: frames {frames[cam.name].shape[1:]} "
                               f"{frames[cam.name].dtype}, spec {spec.task} wants {cam.shape} {cam.dtype}")
    fields = [e["fields"] for e in eps]
    labels = _labels(fields, expert_episodes, label_field, spec.default_label, source)
    terminals = np.array(arrays["terminals"], dtype=bool)
    timeouts = np.array(arrays["timeouts"], dtype=bool)
    rewards = np.asarray(arrays["rewards"], dtype=np.float64)
    episodes, start = [], 0
    for i, (e, label) in enumerate(zip(eps, labels)):
        stop = start + e["length"]
        if e["length"] == 0:
            raise InteropError(f"{where}: episode {i} is empty")
        # An episode the task did not end was cut: oil marks its last step a timeout.
        if not terminals[stop - 1]:
            timeouts[stop - 1] = True
        f = e["fields"]
        outcome = f.get("outcome") or ("terminated" if terminals[stop - 1] else "truncated")
        episodes.append(EpisodeInfo(i, start, e["length"], label, float(rewards[start:stop].sum()), str(outcome),
                                    str(f.get("source", "")), int(f.get("seed", -1)), str(f.get("bag", ""))))
        start = stop
    period_ns = round(1e9 / spec.rate_hz)
    data = {"observations": arrays["observations"], "actions": arrays["actions"], "rewards": rewards,
            "terminals": terminals, "timeouts": timeouts, "stale": np.zeros(n, bool),
            # Neither format keeps oil's clock; times are frame_index / fps from 0, as LeRobot's.
            "timestamps": np.arange(n, dtype=np.int64) * period_ns}
    provenance = [{"imported_from": str(source), "format": fmt, **{k: v for k, v in info.items() if k == "dataset_id"}}]
    report = {"imported": {"format": fmt, "source": str(source), "episodes": len(episodes), "transitions": n,
                           "labels": {lab: labels.count(lab) for lab in sorted(set(labels))}}}
    write_dataset(out, spec, data, episodes, provenance=provenance, report=report, frames=frames)
    return Dataset.load(out)


def describe(fmt: str, out: Path) -> str:
    """How to load what ``export_dataset`` wrote, for the command's last line."""
    if fmt == "lerobot":
        return f"LeRobotDataset(repo_id={out.name!r}, root={str(out)!r})"
    dataset_id = next(Path(out).glob("**/data/metadata.json")).parent.parent.relative_to(out).as_posix()
    return f"MINARI_DATASETS_PATH={out} python -c \"import minari; minari.load_dataset({dataset_id!r})\""
