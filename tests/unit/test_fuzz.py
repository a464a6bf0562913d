"""Fuzzing (hypothesis): task specs, CDR payloads and bag files give a correct read or one
clear error of the project's, never another exception, a hang or a memory blow-up.

500 cases a target here (OIL_FUZZ_EXAMPLES changes it), derandomized so that CI runs the
same cases every time; benchmarks/fuzz_bench.py runs 10 000 new ones a target. The targets
are in tests/fuzz_targets.py."""

import os
import resource

import pytest

import fuzz_targets

EXAMPLES = int(os.environ.get("OIL_FUZZ_EXAMPLES", "500"))


@pytest.mark.parametrize("target", fuzz_targets.TARGETS)
def test_fuzz(target):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    stats = fuzz_targets.run(target, EXAMPLES, raise_failures=True, derandomize=True)
    assert stats["cases"] >= EXAMPLES and stats["failures"] == 0, stats
    assert stats["peak_rss_mb"] - before < 512, f"{target}: memory grew by {stats['peak_rss_mb'] - before:.0f} MB"
