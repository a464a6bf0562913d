#!/usr/bin/env python3
"""Export speed and memory: the bundled reacher corpus (and, with ``--size``, a synthetic locomotion corpus)
written as LeRobot v3 and as Minari through their own writers (oil_nodes.interop).

Times each export end to end (the interop venv's interpreter starting and importing
its library included: that start-up is also measured alone, as the baseline, in the
same run) and reports the writer process's peak resident memory (its VmHWM)
against the size of the dataset: a peak that stays flat as the corpus grows is the
target (one episode in memory plus fixed buffers). ``--size N`` adds a vector corpus of
N transitions shaped like HalfCheetah (17-dim observation, 6-dim action, 1000-step
episodes), generated synthetically. Prints one JSON line; writes benchmarks/results/export.json.

    python benchmarks/export_bench.py [--size 1000000] [--formats lerobot,minari] [--out PATH]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import RESULTS, emit
from oil_nodes import interop
from oil_nodes.dataset import EpisodeInfo, write_dataset
from oil_nodes.ingest import ingest
from oil_nodes.sim.tasks import config_path
from oil_nodes.spec import TaskSpec

REPO = Path(__file__).resolve().parents[1]


def synthetic(path: Path, transitions: int, length: int = 1000) -> Path:
    spec = TaskSpec.load(config_path("halfcheetah"))
    rng = np.random.default_rng(0)
    n, k = transitions, -(-transitions // length)
    lengths = [min(length, n - i * length) for i in range(k)]
    timeouts = np.zeros(n, bool)
    timeouts[np.cumsum(lengths) - 1] = True
    rewards = rng.normal(size=n)
    arrays = dict(observations=rng.normal(size=(n, spec.obs_dim)),
                  actions=rng.uniform(-1, 1, (n, spec.action_dim)), rewards=rewards, terminals=np.zeros(n, bool),
                  timeouts=timeouts, stale=np.zeros(n, bool), timestamps=np.arange(n, dtype=np.int64) * 50_000_000)
    starts = np.cumsum([0] + lengths)[:-1]
    eps = [EpisodeInfo(i, int(s), ln, "expert" if i % 4 == 0 else "unlabelled", float(rewards[s:s + ln].sum()),
                       "truncated") for i, (s, ln) in enumerate(zip(starts, lengths))]
    return write_dataset(path, spec, arrays, eps)


def measure(dataset: Path, fmt: str, work: Path) -> dict:
    start = time.perf_counter()
    interop.export_dataset(dataset, fmt, work / f"out_{fmt}")
    seconds = time.perf_counter() - start
    size = sum(f.stat().st_size for f in (work / f"out_{fmt}").rglob("*") if f.is_file())
    return {"seconds": round(seconds, 2), "peak_rss_mb": round(interop.last_peak_rss / 2**20, 1),
            "output_mb": round(size / 2**20, 2)}


def startup_s(library: str) -> float:
    start = time.perf_counter()
    subprocess.run([str(interop.interop_python()), "-c", f"import {library}"], check=True)
    return round(time.perf_counter() - start, 2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=0, help="also a synthetic corpus of this many transitions")
    parser.add_argument("--formats", default="lerobot,minari")
    parser.add_argument("--out", type=Path, default=RESULTS / "export.json")
    args = parser.parse_args()
    formats = args.formats.split(",")
    record: dict = {"benchmark": "export", "cpus": os.cpu_count(),
                    "startup_s": {"lerobot": startup_s("lerobot.datasets.lerobot_dataset"), "minari": startup_s("minari")}}
    with tempfile.TemporaryDirectory(prefix="oil_export_bench_") as tmp:
        work = Path(tmp)
        reacher = work / "reacher.oilds"
        ingest([REPO / "bags" / "reacher_mixed_mcap"], config_path("reacher"), reacher)
        corpora = {"reacher": reacher}
        if args.size:
            corpora[f"synthetic_{args.size}"] = synthetic(work / "synthetic.oilds", args.size)
        for name, path in corpora.items():
            size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
            entry: dict = {"dataset_mb": round(size / 2**20, 2)}
            from oil_nodes.dataset import Dataset
            ds = Dataset.load(path)
            entry.update(transitions=len(ds), episodes=ds.num_episodes)
            for fmt in formats:
                entry[fmt] = measure(path, fmt, work / name)
                entry[fmt]["transitions_per_s"] = round(len(ds) / entry[fmt]["seconds"])
            record[name] = entry
    emit(record, args.out)


if __name__ == "__main__":
    sys.exit(main())
