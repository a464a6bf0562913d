"""Message classes by type name, for the ROS side only (imports ROS packages lazily).

The core describes types by name ("sensor_msgs/msg/JointState"); the nodes
need the generated Python classes. Kept out of oil_nodes.spec so the core has no
ROS import.
"""

import importlib
import time

import numpy as np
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


class CommandBytes:
    """A spec's command, serialized: ``(action, stamp=None) -> bytes`` for ``Publisher.publish``.

    A named or array command (a Float64MultiArray, a one-point JointTrajectory: the same
    names and lengths every time) is serialized once, and each command writes only its numbers
    into a copy (cdr.CdrTemplate): a JointTrajectory publish took about 70 µs from its object
    here, against 9-23 µs for its bytes, in a loop that waits for every command. Other
    commands (dotted fields such as a Twist's) are serialized from their objects.
    ``stamp`` (a builtin_interfaces/Time) goes into a stamped command's header, except a
    JointTrajectory's, whose stamp 0 means "start now"."""

    def __init__(self, spec):
        from oil_nodes.spec import JOINT_TRAJECTORY_POINT

        self.spec, action = spec, spec.action
        self.command_class = message_class(action.type)
        self.point_class = message_class(JOINT_TRAJECTORY_POINT) if action.point_field else None
        self.stamped = action.has_header and not action.point_field
        self.template, self.fields = None, ()
        if (action.is_named or action.is_array) and action.dim == action.raw_dim:
            from oil_nodes.cdr import CdrTemplate
            from oil_nodes.msgtypes import typestore

            prefix = f"{action.point_field}." if action.point_field else ""
            fields = tuple(prefix + f for f in action.fields)
            stamp_fields = ("header.stamp.sec", "header.stamp.nanosec") if self.stamped else ()
            zero = self.serialize_object(np.zeros(action.dim), None)
            try:
                self.template = CdrTemplate(typestore(), action.type, zero, (*stamp_fields, *fields))
                self.fields = fields
            except ValueError:  # a type the store does not know (allow_outside_types): from objects
                pass

    def message(self, action, stamp=None):
        """The command as a message object."""
        msg = self.spec.action_message(action, self.command_class, self.point_class)
        if self.stamped and stamp is not None:
            msg.header.stamp = stamp
        return msg

    def serialize_object(self, action, stamp) -> bytes:
        from rclpy.serialization import serialize_message

        return serialize_message(self.message(action, stamp))

    def __call__(self, action, stamp=None) -> bytes:
        action = np.asarray(action, dtype=np.float64)
        if self.template is None or action.shape != (self.spec.action.dim,):
            return self.serialize_object(action, stamp)  # a wrong shape raises the spec's MessageError there
        values = dict(zip(self.fields, action.reshape(len(self.fields), -1)))
        if self.stamped:
            values = {"header.stamp.sec": [stamp.sec if stamp else 0],
                      "header.stamp.nanosec": [stamp.nanosec if stamp else 0], **values}
        return self.template.fill(values)
