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


def closed_loop(task: str, checkpoints: dict[str, str], episodes: int, logs: Path, first_seed: int,
                log: Callable[[str], None]) -> dict[str, dict]:
    """Serve each checkpoint ({label: path}) through policy_server against sim_bridge in lock-step
    over ROS, ``episodes`` seeds from ``first_seed`` each: {label: success rate (the episodes
    the task ended), normalized score, mean return}."""
    import numpy as np

    from oil_nodes import procs
    from oil_nodes.nodes.clients import SimClient, client_node, load_policy

    first = next(iter(checkpoints.values()))
    sim = procs.start("sim_bridge", {"task": task, "mode": "lockstep"}, logs / "sim_bridge.log")
    server = procs.start("policy_server", {"checkpoint": first, "use_sim_time": True}, logs / "policy_server.log")
    out = {}
    try:
        with client_node(f"{task}_closed_loop") as (node, executor):
            client = SimClient(node, executor)
            client.wait_ready(60.0)
            for label, checkpoint in checkpoints.items():
                policy_id = load_policy(node, executor, checkpoint)
                res = client.evaluate(episodes, first_seed=first_seed, policy_id=policy_id, command_timeout_s=30.0)
                if not res.success:
                    raise RuntimeError(f"{label}: {res.message} (logs in {logs})")
                success = float(np.mean([o == "terminated" for o in res.result.outcomes]))
                out[label] = {"success_rate": success, "normalized": round(float(res.result.normalized_score), 1),
                              "mean_return": round(float(res.result.mean_return), 3)}
                log(f"  {label:<28} success {success:5.2f}  normalized {res.result.normalized_score:6.1f}")
    finally:
        procs.stop(server, sim)
    return out
