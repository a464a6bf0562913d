"""rclpy helpers for integration tests: a node on the test's own domain, and waiting."""

import time

from oil_nodes.nodes.clients import client_node

# An rclpy context and node on the test's domain, torn down afterwards: ros_node(name, domain).
ros_node = client_node


def spin_until(executor, predicate, timeout_s, step=None):
    """Spin until predicate() is true; call step() between spins. Returns predicate()."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        if step is not None:
            step()
        executor.spin_once(timeout_sec=0.05)
    return predicate()
