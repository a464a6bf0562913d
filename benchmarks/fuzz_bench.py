#!/usr/bin/env python3
"""Fuzzing at depth: 10 000 new (random) cases per target, where the tests run 500 fixed ones.

The targets are tests/fuzz_targets.py's: task specs with random keys, types and values (only
a SpecError allowed); CDR batches of random types against rosbags' deserializer, valid and
damaged (equal values or CdrDecodeError/RaggedFieldError); mcap (none/zstd/lz4) and db3 files
cut or damaged, through ingest's readers (the data, a cut bag's being a prefix of the whole
one's, or IngestError). Here failures are counted, not raised, so that one bug does not hide
others. Prints one JSON line: per target cases run, failures, the first failure, seconds and
the process's peak memory; written to benchmarks/results/fuzz.json.

    python benchmarks/fuzz_bench.py [--examples 10000] [--target bags]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from common import RESULTS, emit

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import fuzz_targets  # noqa: E402  (the test suite's targets, shared)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=int(os.environ.get("OIL_FUZZ_EXAMPLES", "10000")))
    ap.add_argument("--target", action="append", choices=fuzz_targets.TARGETS)
    ap.add_argument("--out", type=Path, default=RESULTS / "fuzz.json")
    args = ap.parse_args()
    results = {t: fuzz_targets.run(t, args.examples, raise_failures=False, derandomize=False)
               for t in args.target or fuzz_targets.TARGETS}
    emit({"benchmark": "fuzz", "examples_per_target": args.examples, "targets": results}, args.out)
    return 1 if any(r["failures"] for r in results.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
