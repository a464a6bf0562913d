"""What every benchmark script shares: print the figures as one JSON line and
write them atomically to benchmarks/results/."""

import fcntl
import json
import os
from collections.abc import Callable
from pathlib import Path

from oil_nodes.atomic import write_error, write_json

RESULTS = Path(__file__).resolve().parent / "results"


def emit(record: dict, out: Path) -> None:
    write_json(out, record, indent=None)
    print(json.dumps(record))


def update_results(path: Path, change: Callable[[dict], None], empty: dict) -> dict:
    """Apply ``change`` to the results file as it is on disk now (``empty`` if there is none)
    and write it back atomically. Runs in parallel (two tasks on two cores) may update the
    same file part by part: a lock makes each read-modify-write whole."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path.with_name(f".{path.name}.lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            doc = json.loads(path.read_text()) if path.is_file() else json.loads(json.dumps(empty))
            change(doc)
            write_json(path, doc)
    except OSError as exc:  # a full disk, a read-only folder: say where; the old file stays as it was
        raise OSError(exc.errno, write_error(path, exc, "results")) from None
    return doc


def ros_environment(domain_base: int = 110) -> None:
    """DDS on loopback only, on a domain of this run's own (for benchmarks that start nodes)."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_DOMAIN_ID", str(domain_base + os.getpid() % 100))
