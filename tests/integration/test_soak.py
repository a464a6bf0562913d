"""Two minutes of `make soak` (benchmarks/soak.py; the hour is not run in CI): sim_bridge in
realtime, policy_server and a recorder; memory does not grow, descriptors do not leak, the
loop keeps its rate and every process stops cleanly."""

import json
import subprocess
import sys

import pytest

from conftest import REPO

SECONDS, SAMPLE_S = 120, 10


@pytest.mark.slow
def test_two_minutes_of_the_soak(tmp_path):
    out = tmp_path / "soak.json"
    run = subprocess.run([sys.executable, REPO / "benchmarks" / "soak.py", "--seconds", str(SECONDS),
                          "--sample-s", str(SAMPLE_S), "--out", out], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    doc = json.loads(out.read_text())
    assert json.loads(run.stdout.strip().splitlines()[-1])["benchmark"] == "soak"
    assert len(doc["samples"]) == SECONDS // SAMPLE_S + 1
    procs = doc["processes"]
    assert set(procs) == {"sim_bridge", "policy_server", "record"}
    for name, p in procs.items():
        assert p["exit_code"] == 0, name
        assert p["fds_last"] == p["fds_first"] and p["fds_max_after_first"] == p["fds_first"], (name, p)
    # The hour's target is 1 %/h (make soak checks it); two minutes of 10 s samples see about
    # 0.5 %/h of noise here (measured 0.1 to 0.6). 2 %/h still catches a leak of 100 bytes a cycle (50 Hz: 17 MiB/h,
    # 3 %/h of policy_server's 580 MiB, 15 %/h of sim_bridge's 110 MiB).
    for name in ("sim_bridge", "policy_server"):
        assert procs[name]["rss_slope_pct_per_h"] < 2.0, (name, procs[name])
    # The recorder settles over its first minute (measured: 10 %/h over the whole run, 5 %/h over
    # the second half, falling); a leak of 100 bytes a message (200 a cycle: 34 %/h of its 85 MiB)
    # is still caught.
    assert procs["record"]["rss_slope_second_half_pct_per_h"] < 15.0, procs["record"]
    # The loop kept its 50 Hz (a shared machine is allowed its late cycles, not lost commands).
    assert doc["cycles"] >= 0.9 * 50 * SECONDS and doc["dropped"] <= 0.01 * doc["cycles"], doc
    assert doc["p50_ms_median"] is not None and doc["p99_drift_pct"] is not None and doc["bag_bytes"] > 0
