"""What the verb modules share: a hidden graph node, waiting on the graph, names, verb groups.

A module of its own so that the entry point (cli) imports the verbs and the
verbs import these helpers, with no import going back up."""

from __future__ import annotations

import os
import time
from contextlib import contextmanager


def add_verbs(commands, name: str, help_text: str):
    parser = commands.add_parser(name, help=help_text)
    verbs = parser.add_subparsers(dest="verb", metavar=f"Call `ros2 {name} <command> -h` for more detailed usage.")
    verbs.required = True
    return verbs


@contextmanager
def graph_node(what: str):
    """A hidden node of its own context, as ros2cli's: (node, executor)."""
    from rclpy.executors import ExternalShutdownException

    from oil_nodes.nodes.clients import client_node

    try:
        with client_node(f"_ros2cli_{what}_{os.getpid()}") as pair:
            yield pair
    except ExternalShutdownException:  # Ctrl-C arrived while spinning
        raise KeyboardInterrupt from None


def wait_for(executor, ready, timeout_s: float | None, waiting_message: str = "", after_s: float = 1.0):
    """Spin until ``ready()`` gives a value (returned) or ``timeout_s`` passes (None).

    No daemon keeps the graph here, so a fresh node discovers it first; the
    message prints once if that takes longer than ``after_s``."""
    start = time.monotonic()
    told = not waiting_message
    while (value := ready()) is None or value is False:
        waited = time.monotonic() - start
        if timeout_s is not None and waited > timeout_s:
            return None
        if not told and waited > after_s:
            print(waiting_message, flush=True)
            told = True
        executor.spin_once(timeout_sec=0.05)
    return value


def absolute_name(name: str) -> str:
    return name if name.startswith("/") else "/" + name
