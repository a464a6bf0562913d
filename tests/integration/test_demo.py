"""make demo's script end to end on tiny budgets: bags to a ranked, evaluated policy and a report."""

import re
import subprocess
import sys

from conftest import REPO


def test_demo_quick_writes_the_report(tmp_path, ros_domain):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, REPO / "scripts" / "demo.py", "--quick", "--out", out],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for step in ("1/5 ingest", "2/5 train", "3/5 closed loop over ROS", "4/5 rank", "5/5 report"):
        assert step in proc.stdout
    scores = [float(x) for x in re.findall(r"closed loop over ROS:\s+(-?[\d.]+)", proc.stdout)]
    assert len(scores) >= 12 and len(set(scores)) > 1  # every candidate scored, and they differ
    report = (out / "report.md").read_text()
    assert "| dwbc_discriminator |" in report and "| candidate |" in report
    # rank's one answer, with its confidence and what it cost in closed loop.
    assert re.search(r"rank's answer, offline: pick: .+ by d on own actions; confidence \d+% of 1000 resamples.*"
                     r"In closed loop it scored -?[\d.]+, -?[\d.]+ below the best", report)
    for png in ("training_curves.png", "closed_loop.png", "ranking.png"):
        assert (out / png).stat().st_size > 5000
