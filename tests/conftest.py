"""Shared test set-up: DDS stays on loopback, and each test gets its own ROS domain."""

import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "src" / "oil_nodes" / "config"

# Fast DDS multicasts discovery on every interface unless told otherwise.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

# Domain ids 0..101 are valid on Linux. Each pytest-xdist worker (make test runs two) takes
# its own block of 20..99, so that two tests running at once never share a domain; the start
# within the block comes from the pid, so that two test sessions are unlikely to share one.
_worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
_workers = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
_block = 80 // _workers
_domains = itertools.count((os.getpid() * 7) % _block)


@pytest.fixture(autouse=True)
def ros_domain():
    """A ROS_DOMAIN_ID of this test's own, exported for subprocesses. Every test gets one,
    also those whose benchmarks or commands start DDS processes without asking for it."""
    domain = 20 + (_worker % _workers) * _block + next(_domains) % _block
    old = os.environ.get("ROS_DOMAIN_ID")
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    yield domain
    if old is None:
        os.environ.pop("ROS_DOMAIN_ID", None)
    else:
        os.environ["ROS_DOMAIN_ID"] = old


@pytest.fixture
def processes():
    """Start helper processes; all are stopped (SIGINT, then SIGKILL) at teardown."""
    started = []

    def start(*args, **kwargs):
        proc = subprocess.Popen(
            [str(a) for a in args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, env=os.environ.copy(), **kwargs,
        )
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.send_signal(2)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def python_exe():
    return sys.executable


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    """A failed test shows the logs its processes wrote (CI keeps nothing else)."""
    report = yield
    tmp = item.funcargs.get("tmp_path") if hasattr(item, "funcargs") else None
    if report.failed and tmp is not None:
        for log in sorted(Path(tmp).rglob("*.log")):
            text = log.read_text(errors="replace")
            report.sections.append((f"log {log.name}", text[-6000:]))
    return report
