"""Message classes by type name, for the ROS side only (imports ROS packages lazily).

The core describes types by name ("sensor_msgs/msg/JointState"); the nodes
need the generated Python classes. Kept out of oil_nodes.spec so the core has no
ROS import.
"""

import importlib
import time

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

# Episode events: reliable and transient local, so that a reader that matches
# late (a client waiting for an episode's END) still gets the recent ones.
EVENT_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Status reports (policy_server's diagnostics): the last few are kept for a
# reader that matches late, so it sees the latest state at once, even when the
# node has gone quiet (sim time stopped at the end of an evaluation).
STATUS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# /tf_static is latched (transient local): a late subscriber still gets the static frames.
TF_STATIC_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def readers_short(wanted: dict, timeout_s: float) -> str:
    """Wait (up to ``timeout_s``) until each writer has matched its wanted number of readers
    ({writer: n}); what is still short, or ''. The writer's own match count: for a reliable
    reader that only stores (a recorder) that match is readiness, since every later sample
    is delivered to it."""
    deadline = time.monotonic() + timeout_s

    def short():
        return [f"{w.topic_name} has {w.get_subscription_count()} of {n} readers"
                for w, n in wanted.items() if w.get_subscription_count() < n]

    while short() and time.monotonic() < deadline:
        time.sleep(0.01)
    missing = short()
    return "; ".join(missing) + f" after {timeout_s:g} s" if missing else ""


def message_class(type_name: str):
    """'sensor_msgs/msg/JointState' -> the generated class sensor_msgs.msg.JointState."""
    package, kind, name = type_name.split("/")
    try:
        module = importlib.import_module(f"{package}.{kind}")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise LookupError(f"message type {type_name}: no Python class installed (is {package} built and sourced?)") from None


def time_msg(stamp_ns: int):
    """builtin_interfaces/Time from integer nanoseconds."""
    from builtin_interfaces.msg import Time

    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def set_fields(msg, fields: dict):
    """Set dotted field paths ({"point.x": 1.0}) on a message; returns it."""
    for path, value in fields.items():
        obj = msg
        *parents, leaf = path.split(".")
        for name in parents:
            obj = getattr(obj, name)
        setattr(obj, leaf, value)
    return msg
