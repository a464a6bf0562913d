"""The layouts: which numbers a topic contributes to a vector, read from and written into messages.

A field path, like "point.x" or "data", was checked against the message type's
definition when the spec loaded (oil_nodes.spec.messages); here it works on
rclpy messages and on rosbags-deserialised messages alike (same attributes).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from oil_nodes import msgtypes

JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_STATE_FIELDS = ("position", "velocity", "effort")
# ros2_control's joint_trajectory_controller takes these: joints by name, values in points[0].
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
JOINT_TRAJECTORY_POINT = "trajectory_msgs/msg/JointTrajectoryPoint"
JOINT_TRAJECTORY_FIELDS = ("positions", "velocities", "accelerations", "effort")
# Frames: the pose of one frame in another, composed from these topics (oil_nodes.tf).
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf", "/tf_static")
POSE_FIELDS = ("position.x", "position.y", "position.z",
               "orientation.x", "orientation.y", "orientation.z", "orientation.w")
# Layouts picked by name that the type fixes: {type: (names field, the sequence whose first element holds the values)}
NAMED_TYPES = {JOINT_STATE: ("name", ""), JOINT_TRAJECTORY: ("joint_names", "points")}
EPISODE_EVENT = "oil_msgs/msg/EpisodeEvent"


class MessageError(ValueError):
    """A message does not fit the spec; the message names the topic and field."""


def checked_vector(value: Any, dim: int, what: str) -> np.ndarray:
    """``value`` as a finite float64 vector of ``dim`` numbers, or a ValueError
    that says ``what`` it was."""
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (dim,):
        raise ValueError(f"{what}: {v.size} values, expected {dim}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{what}: not finite: {v.tolist()}")
    return v



def _get_path(msg: Any, path: tuple[str, ...]) -> Any:
    for name in path:
        msg = getattr(msg, name)
    return msg


def _set_path(msg: Any, path: tuple[str, ...], value: Any) -> None:
    for name in path[:-1]:
        msg = getattr(msg, name)
    setattr(msg, path[-1], value)


def _split(path: str) -> tuple[tuple[str, ...], int | None]:
    """'pose.position.x' -> (('pose', 'position', 'x'), None); 'q[2]' -> (('q',), 2)."""
    base, index = msgtypes.split_index(path)
    return tuple(base.split(".")), index


@dataclass(frozen=True)
class TopicFields:
    """Which numbers a topic contributes to a vector, and in which order.

    Three layouts:
      * named (sensor_msgs/msg/JointState, or any type with a string array of
        names, ``names``): ``joints`` picked by name (the message's order is not
        guaranteed), for each of ``fields`` (numeric arrays with one value per
        name: JointState's position, velocity, effort); field-major: all the
        first field's values, then the second's.
      * arrays: ``fields`` are numeric arrays of ``size`` values each (the
        type's fixed length, or ``size``; std_msgs Float64MultiArray's
        ``data``), in message order, field-major; ``joints`` label them.
      * scalars: ``fields`` are dotted paths to numeric scalars (``point.x``,
        ``pose.orientation.w``, ``data``) or elements of numeric arrays (``q[2]``).
    """

    topic: str
    type: str
    fields: tuple[str, ...]
    joints: tuple[str, ...] = ()
    size: int | None = None  # arrays layout only
    names_field: str = ""  # named layout: the field that holds the names ("name" of JointState)
    point_field: str = ""  # named layout: the values are in element 0 of this sequence (JointTrajectory's "points")
    stamped: bool | None = None  # the type starts with a std_msgs/Header (None: look it up in Jazzy's types)

    @property
    def is_named(self) -> bool:
        return bool(self.names_field)

    @property
    def is_array(self) -> bool:
        return self.size is not None

    @property
    def raw_dim(self) -> int:
        """How many numbers are read from one message (before ``finish``)."""
        if self.is_named:
            return len(self.joints) * len(self.fields)
        if self.is_array:
            return self.size * len(self.fields)
        return len(self.fields)

    @property
    def dim(self) -> int:
        return self.raw_dim

    def finish(self, raw: np.ndarray) -> np.ndarray:
        """Raw numbers (``(..., raw_dim)``) to the vector; the identity here."""
        return raw

    def raw_fields(self) -> list[str]:
        """The field (named or array field, or dotted path) of each raw number."""
        if self.is_named:
            return [f for f in self.fields for _ in self.joints]
        if self.is_array:
            return [f for f in self.fields for _ in range(self.size)]
        return list(self.fields)

    def names(self) -> list[str]:
        return self.raw_names()

    def raw_names(self) -> list[str]:
        """A label per raw number, e.g. ``/joint_states/position/elbow``."""
        if self.is_named:
            return [f"{self.topic}/{f}/{j}" for f in self.fields for j in self.joints]
        if self.is_array:
            labels = self.joints or tuple(str(i) for i in range(self.size))
            return [f"{self.topic}/{f}/{j}" for f in self.fields for j in labels]
        return [f"{self.topic}/{f}" for f in self.fields]

    @property
    def has_header(self) -> bool:
        return msgtypes.has_header(self.type) if self.stamped is None else self.stamped

    def to_vector(self, msg: Any) -> np.ndarray:
        """The numbers of one message, in spec order (float64)."""
        return self.finish(self.read_raw(msg))

    def read_raw(self, msg: Any) -> np.ndarray:
        """The raw numbers of one message (``raw_dim``), before ``finish``."""
        if self.is_named:
            return self._named_to_vector(msg)
        if self.is_array:
            out = np.empty((len(self.fields), self.size), dtype=np.float64)
            for k, f in enumerate(self.fields):
                data = np.asarray(_get_path(msg, _split(f)[0]), dtype=np.float64)
                if data.shape != (self.size,):
                    raise MessageError(
                        f"topic {self.topic}: field {f} has {data.size} values, the spec expects {self.size}")
                out[k] = data
            return out.reshape(-1)
        out = np.empty(len(self.fields), dtype=np.float64)
        for i, path in enumerate(self.fields):
            parts, index = _split(path)
            value = _get_path(msg, parts)
            if index is not None:
                if index >= len(value):
                    raise MessageError(f"topic {self.topic}: field {path}: {parts[-1]} has {len(value)} values")
                value = value[index]
            out[i] = value
        return out

    def _named_to_vector(self, msg: Any) -> np.ndarray:
        names = list(getattr(msg, self.names_field))
        if self.point_field:
            points = getattr(msg, self.point_field)
            if not len(points):
                raise MessageError(f"topic {self.topic}: no {self.point_field} in the message")
            values_of = points[0]
        else:
            values_of = msg
        index = {n: i for i, n in enumerate(names)}
        missing = [j for j in self.joints if j not in index]
        if missing:
            raise MessageError(
                f"topic {self.topic}: joint(s) {missing} not in the message's names {names}"
            )
        rows = [index[j] for j in self.joints]
        out = np.empty((len(self.fields), len(rows)), dtype=np.float64)
        for k, fname in enumerate(self.fields):
            values = np.asarray(_get_path(values_of, _split(fname)[0]), dtype=np.float64)
            if values.size != len(names):
                raise MessageError(
                    f"topic {self.topic}: field {fname} has {values.size} values "
                    f"for {len(names)} joint names"
                )
            out[k] = values[rows]
        return out.reshape(-1)

    def to_message(self, vector: Sequence[float], msg: Any, point: Any = None, period_s: float = 0.0) -> Any:
        """Write ``vector`` into ``msg`` (a fresh message instance) and return it.
        A JointTrajectory gets one point, ``point`` (a fresh JointTrajectoryPoint),
        ``period_s`` from the start."""
        vector = np.asarray(vector, dtype=np.float64)
        if self.dim != self.raw_dim:
            raise MessageError(f"topic {self.topic}: the spec omits values of it; a message cannot be written back")
        if vector.shape != (self.dim,):
            raise MessageError(
                f"topic {self.topic}: vector of shape {vector.shape}, the spec expects ({self.dim},)"
            )
        if self.is_named or self.is_array:
            target = msg
            if self.is_named:
                _set_path(msg, (self.names_field,), list(self.joints))
            if self.point_field:
                if point is None:
                    raise MessageError(f"topic {self.topic}: a {self.type} command needs a point to fill")
                sec, nanosec = divmod(int(round(period_s * 1e9)), 1_000_000_000)
                point.time_from_start.sec, point.time_from_start.nanosec = sec, nanosec
                setattr(msg, self.point_field, [point])
                target = point
            per_field = vector.reshape(len(self.fields), -1)
            for fname, values in zip(self.fields, per_field):
                _set_path(target, _split(fname)[0], [float(v) for v in values])
            return msg
        elements: dict[tuple[str, ...], dict[int, float]] = {}
        for path, value in zip(self.fields, vector):
            parts, index = _split(path)
            if index is None:
                _set_path(msg, parts, float(value))
            else:
                elements.setdefault(parts, {})[index] = float(value)
        for parts, values in elements.items():  # an array's unnamed elements are 0
            _set_path(msg, parts, [values.get(i, 0.0) for i in range(max(values) + 1)])
        return msg


@dataclass(frozen=True)
class ObservationSource(TopicFields):
    # Older than this (seconds) at sample time makes the sample stale;
    # None: never stale (a latched topic, such as a target set once per episode).
    max_age_s: float | None = None
    # JointState only: (field, joints) pairs left out of the vector, e.g. the
    # planar walkers' x position (gymnasium leaves it out of the observation).
    omit: tuple[tuple[str, tuple[str, ...]], ...] = ()
    # (field, low, high): the field's values are clipped to [low, high] in the
    # vector, e.g. gymnasium's Hopper and Walker2d clip velocities to +-10.
    clip: tuple[tuple[str, float, float], ...] = ()
    # A frame's pose from /tf and /tf_static: (parent frame, child frame); the entry's
    # topic is then the name /tf/<parent>/<child>, not a topic of its own.
    frames: tuple[str, ...] = ()

    @property
    def is_tf(self) -> bool:
        return bool(self.frames)

    def _keep(self) -> np.ndarray:
        """Indices of the raw numbers that stay in the vector."""
        if not self.omit:
            return np.arange(self.raw_dim)
        left_out = {(f, j) for f, joints in self.omit for j in joints}
        pairs = [(f, j) for f in self.fields for j in self.joints]
        return np.array([i for i, p in enumerate(pairs) if p not in left_out], dtype=int)

    @property
    def dim(self) -> int:
        return len(self._keep())

    def names(self) -> list[str]:
        raw = self.raw_names()
        return [raw[i] for i in self._keep()]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-element clip bounds of the vector (-inf, inf where none)."""
        fields = [self.raw_fields()[i] for i in self._keep()]
        lo, hi = np.full(len(fields), -np.inf), np.full(len(fields), np.inf)
        for f, low, high in self.clip:
            at = [i for i, name in enumerate(fields) if name == f]
            lo[at], hi[at] = low, high
        return lo, hi

    def finish(self, raw: np.ndarray) -> np.ndarray:
        """Leave out the omitted joints, then clip."""
        out = raw[..., self._keep()] if self.omit else raw
        if self.clip:
            lo, hi = self.bounds()
            out = np.clip(out, lo, hi)  # NaN stays NaN: on_nonfinite still sees it
        return out


@dataclass(frozen=True)
class ActionSpec(TopicFields):
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()
    # The observation names the action dimensions are relative to (``relative_to``), or (),
    # and the largest step a command takes from them (``max_step``, per dimension).
    relative_to: tuple[str, ...] = ()
    max_step: tuple[float, ...] = ()

    def clip(self, action: np.ndarray) -> np.ndarray:
        return np.clip(action, self.low, self.high)


@dataclass(frozen=True)
class RewardSpec:
    topic: str
    type: str
    field: str = "data"

    def value(self, msg: Any) -> float:
        return float(_get_path(msg, tuple(self.field.split("."))))


@dataclass(frozen=True)
class EpisodeSpec:
    source: str  # one of EPISODE_SOURCES
    topic: str | None = None  # episode_events
    gap_s: float | None = None  # gap

