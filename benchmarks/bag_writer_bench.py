#!/usr/bin/env python3
"""The recorder's memory per flush: what BagWriter keeps between flushes of an mcap bag (each
flush closes a chunk, whose index rosbags holds for the summary until the bag closes),
against rosbags' own BytesIO per chunk, in the same run (traced by tracemalloc).

An hour's recording at record's flush_period_s (0.5 s) is 7200 flushes; the figure times
7200 is the memory an hour of flushing adds. Five topics, five messages each a flush, as
the soak's reacher. Prints one JSON line; written to benchmarks/results/bag_writer.json.

    python benchmarks/bag_writer_bench.py [--flushes 7200]
"""

from __future__ import annotations

import argparse
import tempfile
import tracemalloc
from pathlib import Path

from rosbags.typesys import Stores, get_typestore

from common import RESULTS, emit
from oil_nodes.bagio import BagWriter

TOPICS = ("/a", "/b", "/c", "/d", "/e")


class UncompactedWriter(BagWriter):
    """The baseline: rosbags' chunk indexes left as they are."""

    def _compact_chunk_indexes(self) -> None:
        pass


def bytes_per_flush(writer_class: type[BagWriter], flushes: int, folder: Path) -> float:
    writer = writer_class(folder / writer_class.__name__, "mcap", get_typestore(Stores.ROS2_JAZZY))
    for topic in TOPICS:
        writer.add_topic(topic, "std_msgs/msg/Float64")
    writer.open()
    stamp = 0

    def flush_times(n: int) -> None:
        nonlocal stamp
        for _ in range(n):
            for topic in TOPICS:
                for _ in range(5):
                    stamp += 1000
                    writer.write(topic, stamp, bytes(12))
            writer.flush()

    flush_times(100)  # past the first allocations
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    flush_times(flushes)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    writer.close()
    return grown / flushes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flushes", type=int, default=7200)
    parser.add_argument("--out", type=Path, default=RESULTS / "bag_writer.json")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        ours = bytes_per_flush(BagWriter, args.flushes, Path(tmp))
        rosbags = bytes_per_flush(UncompactedWriter, args.flushes, Path(tmp))
    emit({"benchmark": "bag_writer", "flushes": args.flushes, "bytes_per_flush": round(ours, 1),
          "rosbags_bytes_per_flush": round(rosbags, 1), "ratio": round(ours / rosbags, 3),
          "mib_per_hour_at_0_5_s": round(ours * 7200 / 2**20, 3)}, args.out)


if __name__ == "__main__":
    main()
