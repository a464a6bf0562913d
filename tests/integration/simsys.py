"""A running sim_bridge (+ optional demonstrator) as separate processes, for tests."""

import contextlib

from rosutil import ros_node

from oil_nodes import procs
from oil_nodes.nodes.clients import SimClient


@contextlib.contextmanager
def sim_system(tmp_path, domain, task="reacher", level="expert", mode="lockstep", **sim_params):
    """Yields (node, executor, SimClient, {name: process}); logs in tmp_path."""
    running = {"sim_bridge": procs.start("sim_bridge", {"task": task, "mode": mode, **sim_params},
                                         tmp_path / "sim_bridge.log")}
    if level:
        running["demonstrator"] = procs.start("demonstrator", {"task": task, "level": level},
                                              tmp_path / "demonstrator.log")
    try:
        with ros_node("test_client", domain) as (node, executor):
            client = SimClient(node, executor)
            client.wait_ready(60.0)
            yield node, executor, client, running
    finally:
        procs.stop(*running.values())


def logs(tmp_path):
    return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(tmp_path.glob("*.log")))
