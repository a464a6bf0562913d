"""The task spec: one YAML file that says what a robot's observation and action are.

Ingest reads bags through it, datasets and checkpoints store it, the policy
server builds observations and publishes actions through it, and the sim
bridge speaks its topics. So one observation vector means the same thing from
a bag, a live robot and the simulator. The format is documented in README.md
("The task spec").

The spec is validated once, here, into frozen dataclasses; the rest of the
code trusts it. Every error names the file and the key that is wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import yaml

from oil_nodes import msgtypes

SPEC_VERSION = 1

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

# libyaml's loader where PyYAML has it: the same documents, about ten times faster.
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def load_yaml(text: str) -> Any:
    return yaml.load(text, Loader=_YAML_LOADER)
LABELS = ("expert", "unlabelled")
EPISODE_SOURCES = ("episode_events", "per_bag", "gap")
ON_STALE = ("drop", "keep")
ON_NONFINITE = ("reject", "drop")
DEFAULT_STALE_PERIODS = 3  # max_age_s when a topic does not set one


class SpecError(ValueError):
    """A task spec is malformed; the message names the file and key."""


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


# --------------------------------------------------------------------------
# Field access. One message field path, like "point.x" or "data", resolved
# against the message type's definition at load time; at run time it works on
# rclpy messages and on rosbags-deserialised messages alike (same attributes).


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


@dataclass(frozen=True)
class TaskSpec:
    task: str
    rate_hz: float
    observation: tuple[ObservationSource, ...]
    action: ActionSpec
    reward: RewardSpec | None
    episodes: EpisodeSpec
    default_label: str = "unlabelled"
    on_stale: str = "drop"
    on_nonfinite: str = "reject"
    description: str = ""
    # observation_order: where each element of the concatenated entries goes
    # (vector[i] = concatenated[order[i]]); () keeps the entries' order.
    order: tuple[int, ...] = ()
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    # ---- loading ------------------------------------------------------

    @classmethod
    def load(cls, path: str | Path, bag_definitions: Mapping[str, str] | None = None,
             allow_outside_types: bool = False) -> "TaskSpec":
        """Read a spec file. ``bag_definitions`` ({type: .msg text}, as a bag carries
        them) define the custom types the spec names and does not define itself. The
        .msg files under ``types`` must be inside the spec's folder (a spec is input
        from others: it reads no file elsewhere) unless ``allow_outside_types``."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise SpecError(f"task spec {path}: cannot read: {exc.strerror}") from None
        return cls.from_yaml(text, source=str(path), base_dir=path.parent, bag_definitions=bag_definitions,
                             allow_outside_types=allow_outside_types)

    @classmethod
    def from_yaml(cls, text: str, source: str = "<string>", base_dir: Path | None = None,
                  bag_definitions: Mapping[str, str] | None = None, allow_outside_types: bool = False) -> "TaskSpec":
        try:
            data = load_yaml(text)
        except yaml.YAMLError as exc:
            raise SpecError(f"task spec {source}: not valid YAML: {exc}") from None
        return cls.from_dict(data, source=source, base_dir=base_dir, bag_definitions=bag_definitions,
                             allow_outside_types=allow_outside_types)

    @classmethod
    def from_dict(cls, data: Any, source: str = "<dict>", base_dir: Path | None = None,
                  bag_definitions: Mapping[str, str] | None = None, allow_outside_types: bool = False) -> "TaskSpec":
        return _SpecParser(source, base_dir, bag_definitions, allow_outside_types).parse(data)

    def custom_types(self) -> dict[str, str]:
        """The non-Jazzy types the spec uses: {name: .msg text} (stored with it)."""
        return {name: item["msg"] for name, item in (self.raw.get("types") or {}).items()}

    def to_dict(self) -> dict[str, Any]:
        """The spec as plain data, as stored in datasets and checkpoints."""
        return dict(self.raw)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    # ---- the vectors ----------------------------------------------------

    @property
    def obs_dim(self) -> int:
        return sum(s.dim for s in self.observation)

    @property
    def action_dim(self) -> int:
        return self.action.dim

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def observation_names(self) -> list[str]:
        names = [n for s in self.observation for n in s.names()]
        return [names[i] for i in self.order] if self.order else names

    def observation_topics(self) -> list[str]:
        return [s.topic for s in self.observation]

    def input_topics(self) -> dict[str, str]:
        """The topics the observation is read from, {topic: type}: each entry's, and
        /tf and /tf_static for the frames' poses."""
        out = {s.topic: s.type for s in self.observation if not s.is_tf}
        if any(s.is_tf for s in self.observation):
            out.update({t: TF_MESSAGE for t in TF_TOPICS})
        return out

    @property
    def tf_entries(self) -> list["ObservationSource"]:
        return [s for s in self.observation if s.is_tf]

    def observation_vector(self, latest: Mapping[str, Any]) -> np.ndarray:
        """Concatenate the latest message of every observation topic, in spec order."""
        parts = []
        for src in self.observation:
            if src.topic not in latest:
                raise MessageError(f"topic {src.topic}: no message received yet")
            parts.append(src.to_vector(latest[src.topic]))
        return self.assemble(parts)

    def assemble(self, parts: Sequence[np.ndarray]) -> np.ndarray:
        """The observation from each entry's numbers (``(..., dim)`` arrays, one
        per entry, in entry order): concatenated, then put in ``observation_order``."""
        if not parts:
            return np.empty(0)
        out = np.concatenate(parts, axis=-1)
        return out[..., self.order] if self.order else out

    def action_vector(self, msg: Any) -> np.ndarray:
        return self.action.to_vector(msg)

    def action_message(self, action: Sequence[float], msg_factory: Callable[[], Any],
                       point_factory: Callable[[], Any] | None = None) -> Any:
        """Build the command message; ``msg_factory`` makes an empty one (the
        rclpy class, say), so that this module needs no ROS import; a
        JointTrajectory's point comes from ``point_factory``, one control period ahead."""
        point = point_factory() if point_factory is not None else None
        return self.action.to_message(action, msg_factory(), point, self.period_s)

    def differences(self, other: "TaskSpec") -> list[str]:
        """What differs between two specs in what reaches or leaves the policy,
        one line each; empty when a policy made for one runs on the other."""
        out = []
        if self.rate_hz != other.rate_hz:
            out.append(f"rate_hz: {self.rate_hz} != {other.rate_hz}")
        if self.observation_names() != other.observation_names():
            out.append(
                f"observation: {self.observation_names()} != {other.observation_names()}"
            )
        for a, b in zip(self.observation, other.observation):
            if a.type != b.type:
                out.append(f"observation {a.topic}: type {a.type} != {b.type}")
            if a.clip != b.clip:
                out.append(f"observation {a.topic}: clip {list(a.clip)} != {list(b.clip)}")
        if self.action.names() != other.action.names() or self.action.type != other.action.type:
            out.append(
                f"action: {self.action.type} {self.action.names()} != "
                f"{other.action.type} {other.action.names()}"
            )
        if self.action.low != other.action.low or self.action.high != other.action.high:
            out.append(
                f"action limits: {self.action.low}..{self.action.high} != "
                f"{other.action.low}..{other.action.high}"
            )
        return out


# --------------------------------------------------------------------------
# Validation. Each check names the key path, e.g. "observation[1].fields[0]".


class _SpecParser:
    TOP_KEYS = {
        "version", "task", "description", "rate_hz", "observation", "action",
        "reward", "episodes", "labels", "on_stale", "on_nonfinite", "observation_order", "types",
    }

    def __init__(self, source: str, base_dir: Path | None = None, bag_definitions: Mapping[str, str] | None = None,
                 allow_outside_types: bool = False):
        self.source, self.base_dir, self.allow_outside_types = source, base_dir, allow_outside_types
        self.bag_definitions = dict(bag_definitions or {})
        self.store = msgtypes.typestore()

    def fail(self, key: str, why: str) -> SpecError:
        return SpecError(f"task spec {self.source}: {key}: {why}")

    def mapping(self, value: Any, key: str, allowed: set[str], required: Sequence[str]) -> dict:
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a mapping, got {type(value).__name__}")
        unknown = sorted(set(value) - allowed)
        if unknown:
            raise self.fail(
                f"{key}.{unknown[0]}" if key else unknown[0],
                f"unknown key (allowed: {', '.join(sorted(allowed))})",
            )
        for req in required:
            if req not in value:
                raise self.fail(f"{key}.{req}" if key else req, "missing required key")
        return value

    def string(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or not value:
            raise self.fail(key, f"expected a non-empty string, got {value!r}")
        return value

    def number(self, value: Any, key: str, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(key, f"expected a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(key, f"must be > 0, got {value!r}")
        return float(value)

    def choice(self, value: Any, key: str, options: Sequence[str]) -> str:
        if value not in options:
            raise self.fail(key, f"{value!r} is not one of {', '.join(options)}")
        return value

    def string_list(self, value: Any, key: str) -> tuple[str, ...]:
        if not isinstance(value, list) or not value:
            raise self.fail(key, f"expected a non-empty list, got {value!r}")
        items = tuple(self.string(v, f"{key}[{i}]") for i, v in enumerate(value))
        dupes = sorted({v for v in items if items.count(v) > 1})
        if dupes:
            raise self.fail(key, f"repeated entries {dupes}")
        return items

    def topic(self, value: Any, key: str) -> str:
        topic = self.string(value, key)
        if not topic.startswith("/"):
            raise self.fail(key, f"topic {topic!r} must be absolute (start with '/')")
        return topic

    def msg_type(self, value: Any, key: str) -> str:
        name = msgtypes.normalize(self.string(value, key))
        if not msgtypes.is_known(name, self.store):
            raise self.fail(
                key,
                f"unknown message type {value!r}: not a ROS 2 Jazzy standard type, and no definition of it "
                f"(give one under 'types', a .msg file; ingest and spec_check --bag take it from the bag)",
            )
        return name

    def types(self, value: Any) -> tuple[dict[str, str], dict[str, str]]:
        """The spec's custom types and the bags' definitions of those it does not
        define: ({name: .msg text}, {name: .msg text}). The spec's are .msg files
        (relative to its folder) or ``{msg: text}`` (as stored in datasets and
        checkpoints). A type that both define, or a bag's definition carries as a
        dependency, must have the same fields in both."""
        own: dict[str, str] = {}
        value = {} if value is None else value
        for name, item in self.mapping(value, "types", set(value) if isinstance(value, dict) else set(), []).items():
            key, name = f"types.{name}", msgtypes.normalize(name)
            if isinstance(item, dict) and set(item) == {"msg"}:
                own[name] = self.string(item["msg"], f"{key}.msg")
            else:
                path = Path(self.string(item, key))
                path = path if path.is_absolute() or self.base_dir is None else self.base_dir / path
                if self.base_dir is not None and not self.allow_outside_types and \
                        not path.resolve().is_relative_to(self.base_dir.resolve()):
                    raise self.fail(key, f"{path} is outside the spec's folder {self.base_dir} (a symlink that "
                                         f"leads out counts); --allow-outside-types reads it")
                try:
                    own[name] = path.read_text()
                except OSError as exc:
                    raise self.fail(key, f"cannot read {path}: {exc.strerror}") from None
        defined = {}
        for name, text in own.items():
            defined.update(self._parsed(name, text, f"types.{name}"))
        from_bags = {}
        for name, text in self.bag_definitions.items():
            for dep, fields in self._parsed(name, text, f"the bag's {name}").items():
                if dep in defined and defined[dep] != fields:
                    raise self.fail(f"types.{dep}", "the bag's definition of it has other fields than the spec's")
            if name not in own:
                from_bags[name] = text
        return own, from_bags

    def _parsed(self, name: str, text: str, key: str) -> dict:
        """{type: its fields} of a .msg text and the dependencies it carries."""
        from rosbags.typesys import get_types_from_msg

        try:
            return {k: v[1] for k, v in get_types_from_msg(text, name).items()}
        except Exception as exc:  # rosbags' parser raises its own error types
            raise self.fail(key, f"not a valid .msg definition: {exc}") from None

    def tf_entry(self, item: dict, key: str, max_age: float | None) -> "ObservationSource":
        """A frame's pose in another, from /tf and /tf_static: ``tf: {parent, child}``."""
        frames = self.mapping(item["tf"], f"{key}.tf", {"parent", "child"}, ["parent", "child"])
        parent, child = (self.string(frames[k], f"{key}.tf.{k}").lstrip("/") for k in ("parent", "child"))
        if parent == child:
            raise self.fail(f"{key}.tf", f"parent and child are the same frame {parent!r}")
        fields = self.string_list(item.get("fields", list(POSE_FIELDS)), f"{key}.fields")
        for i, f in enumerate(fields):
            self.choice(f, f"{key}.fields[{i}]", POSE_FIELDS)
        return ObservationSource(topic=f"/tf/{parent}/{child}", type=TF_MESSAGE, fields=fields, stamped=False,
                                 max_age_s=max_age, frames=(parent, child))

    def topic_fields(self, item: dict, key: str, kind: type, **extra: Any) -> TopicFields:
        topic = self.topic(item["topic"], f"{key}.topic")
        mtype = self.msg_type(item["type"], f"{key}.type")
        joints = self.string_list(item["joints"], f"{key}.joints") if "joints" in item else ()
        arrays = msgtypes.numeric_arrays(mtype, self.store)
        stamped = msgtypes.has_header(mtype, self.store)
        names_field, point_field = NAMED_TYPES.get(mtype, (item.get("names", ""), ""))
        if names_field:
            if "names" in item and mtype in NAMED_TYPES:
                raise self.fail(f"{key}.names", f"{mtype}'s names are its {names_field!r} field")
            strings = msgtypes.string_sequences(mtype, self.store)
            if names_field not in strings:
                raise self.fail(f"{key}.names", f"{names_field!r} is not a string array of {mtype} "
                                                f"(string arrays: {', '.join(strings) or 'none'})")
            if not joints:
                what = "JointState" if mtype == JOINT_STATE else f"{mtype} (names: {names_field})"
                raise self.fail(f"{key}.joints", f"{what} needs the joint names, in order")
            if "fields" not in item and mtype not in NAMED_TYPES:
                raise self.fail(f"{key}.fields", "missing required key")
            fields = self.string_list(item.get("fields", ["positions" if point_field else "position"]), f"{key}.fields")
            for i, f in enumerate(fields):
                if mtype in NAMED_TYPES:
                    self.choice(f, f"{key}.fields[{i}]", JOINT_TRAJECTORY_FIELDS if point_field else JOINT_STATE_FIELDS)
                elif arrays.get(f, -1) != 0:
                    raise self.fail(f"{key}.fields[{i}]", f"{f!r} is not a numeric sequence of {mtype} "
                                                          f"(one value per name; sequences: "
                                                          f"{', '.join(a for a, n in arrays.items() if n == 0) or 'none'})")
            return kind(topic=topic, type=mtype, fields=fields, joints=joints, names_field=names_field,
                        point_field=point_field, stamped=stamped, **extra)
        fields = self.string_list(item["fields"], f"{key}.fields") if "fields" in item else None
        if fields is None:
            only = msgtypes.numeric_array_field(mtype, self.store)
            if only is None:
                raise self.fail(f"{key}.fields", "missing required key")
            fields = (only,)
        if all(f in arrays for f in fields):  # whole arrays
            fixed = {f: arrays[f] for f in fields if arrays[f]}
            if len(set(fixed.values())) > 1:
                raise self.fail(f"{key}.fields", f"arrays of different lengths {[arrays[f] for f in fields]}")
            if "size" in item:
                size = int(self.number(item["size"], f"{key}.size", positive=True))
                for f, n in fixed.items():
                    if n != size:
                        raise self.fail(f"{key}.size", f"{size}, but {f} has {n} elements")
            elif fixed:
                size = next(iter(fixed.values()))
            elif joints:
                size = len(joints)
            else:
                raise self.fail(f"{key}.size", f"{mtype} needs 'size' (or 'joints'): how many values each of "
                                               f"{list(fields)} holds")
            if joints and len(joints) != size:
                raise self.fail(f"{key}.joints", f"{len(joints)} joints for {size} values")
            return kind(topic=topic, type=mtype, fields=fields, joints=joints, size=size, stamped=stamped, **extra)
        if joints:
            raise self.fail(f"{key}.joints", f"joints only apply to entries picked by name or to whole arrays, "
                                             f"not to {mtype}'s scalars")
        for i, f in enumerate(fields):
            why = msgtypes.check_scalar_path(mtype, f, self.store)
            if why:
                raise self.fail(f"{key}.fields[{i}]", why + (" (or list whole arrays only)" if f in arrays else ""))
        return kind(topic=topic, type=mtype, fields=fields, joints=joints, stamped=stamped, **extra)

    def parse(self, data: Any) -> TaskSpec:
        d = self.mapping(data, "", self.TOP_KEYS, ["task", "rate_hz", "observation", "action", "episodes"])
        if d.get("version", SPEC_VERSION) != SPEC_VERSION:
            raise self.fail("version", f"unsupported spec version {d['version']!r} (this oil reads {SPEC_VERSION})")
        task = self.string(d["task"], "task")
        rate = self.number(d["rate_hz"], "rate_hz", positive=True)
        own_types, bag_types = self.types(d.get("types"))
        if own_types or bag_types:
            self.store = msgtypes.store_with({**own_types, **bag_types})

        obs_items = d["observation"]
        if not isinstance(obs_items, list) or not obs_items:
            raise self.fail("observation", "expected a non-empty list of topics")
        observation = []
        for i, item in enumerate(obs_items):
            key = f"observation[{i}]"
            is_tf = isinstance(item, dict) and "tf" in item
            item = self.mapping(item, key, {"tf", "fields", "max_age_s", "clip"} if is_tf else
                                {"topic", "type", "joints", "names", "fields", "size", "max_age_s", "omit", "clip"},
                                [] if is_tf else ["topic", "type"])
            if "max_age_s" not in item:
                max_age = DEFAULT_STALE_PERIODS / rate
            elif item["max_age_s"] is None:
                max_age = None
            else:
                max_age = self.number(item["max_age_s"], f"{key}.max_age_s", positive=True)
            if is_tf:
                src = self.tf_entry(item, key, max_age)
            else:
                src = self.topic_fields(item, key, ObservationSource, max_age_s=max_age)
            omit = self.omit(item.get("omit"), f"{key}.omit", src)
            clip = self.clip(item.get("clip"), f"{key}.clip", src)
            src = ObservationSource(**{**src.__dict__, "omit": omit, "clip": clip})
            if src.dim == 0:
                raise self.fail(f"{key}.omit", "leaves nothing of the topic in the observation")
            observation.append(src)
        topics = [s.topic for s in observation]
        for i, t in enumerate(topics):
            if topics.index(t) != i:
                raise self.fail(f"observation[{i}].topic", f"{t} is listed twice; list all its fields in one entry")

        order = self.order(d.get("observation_order"), "observation_order", observation)

        a = self.mapping(d["action"], "action", {"topic", "type", "joints", "names", "fields", "size", "low", "high"},
                         ["topic", "type", "low", "high"])
        action = self.topic_fields(a, "action", ActionSpec, low=(), high=())
        low = self.bounds(a["low"], "action.low", action.dim)
        high = self.bounds(a["high"], "action.high", action.dim)
        for i, (lo, hi) in enumerate(zip(low, high)):
            if not lo < hi:
                raise self.fail(f"action.high[{i}]", f"must be > action.low[{i}] ({hi} <= {lo})")
        action = ActionSpec(**{**action.__dict__, "low": low, "high": high})
        if action.topic in topics:
            raise self.fail("action.topic", f"{action.topic} is also an observation topic")

        reward = None
        if d.get("reward") is not None:
            r = self.mapping(d["reward"], "reward", {"topic", "type", "field"}, ["topic", "type"])
            rtype = self.msg_type(r["type"], "reward.type")
            rfield = self.string(r.get("field", "data"), "reward.field")
            why = msgtypes.check_scalar_path(rtype, rfield, self.store)
            if why:
                raise self.fail("reward.field", why)
            reward = RewardSpec(self.topic(r["topic"], "reward.topic"), rtype, rfield)

        e = self.mapping(d["episodes"], "episodes", {"from", "topic", "gap_s"}, ["from"])
        esource = self.choice(e["from"], "episodes.from", EPISODE_SOURCES)
        if esource == "episode_events":
            episodes = EpisodeSpec(esource, topic=self.topic(e.get("topic"), "episodes.topic"))
        elif esource == "gap":
            episodes = EpisodeSpec(esource, gap_s=self.number(e.get("gap_s"), "episodes.gap_s", positive=True))
        else:
            episodes = EpisodeSpec(esource)
        for k in ("topic", "gap_s"):
            if k in e and getattr(episodes, k) is None:
                raise self.fail(f"episodes.{k}", f"does not apply to episodes from {esource}")

        labels = self.mapping(d.get("labels", {}), "labels", {"default"}, [])
        default_label = self.choice(labels.get("default", "unlabelled"), "labels.default", LABELS)

        # Stored with the spec (datasets, checkpoints): its own types, and the bags' it uses.
        used = msgtypes.referenced({src.type for src in observation} | {action.type} |
                                   ({reward.type} if reward else set()), self.store)
        kept = {**own_types, **{name: text for name, text in bag_types.items() if name in used}}
        raw = {**data, "types": {name: {"msg": text} for name, text in kept.items()}} if kept else data
        return TaskSpec(
            task=task,
            rate_hz=rate,
            observation=tuple(observation),
            action=action,
            reward=reward,
            episodes=episodes,
            default_label=default_label,
            on_stale=self.choice(d.get("on_stale", "drop"), "on_stale", ON_STALE),
            on_nonfinite=self.choice(d.get("on_nonfinite", "reject"), "on_nonfinite", ON_NONFINITE),
            description=str(d.get("description", "")),
            order=order,
            raw=raw,
        )

    def order(self, value: Any, key: str, observation: Sequence[ObservationSource]) -> tuple[int, ...]:
        """observation_order: a list of name prefixes (``/joint_states/position``,
        ``/odom/pose``); the vector takes the names that start with each prefix,
        in entry order, prefix after prefix. Every name must match exactly one."""
        if value is None:
            return ()
        prefixes = self.string_list(value, key)
        names = [n for s in observation for n in s.names()]
        order: list[int] = []
        owner: dict[int, str] = {}
        for i, prefix in enumerate(prefixes):
            hits = [k for k, n in enumerate(names) if n.startswith(prefix)]
            if not hits:
                raise self.fail(f"{key}[{i}]", f"{prefix!r} starts none of the observation's names")
            for k in hits:
                if k in owner:
                    raise self.fail(f"{key}[{i}]", f"{names[k]} is also matched by {owner[k]!r}")
                owner[k] = prefix
            order += hits
        missing = [n for k, n in enumerate(names) if k not in owner]
        if missing:
            raise self.fail(key, f"no prefix matches {missing}")
        return tuple(order)

    def omit(self, value: Any, key: str, src: TopicFields) -> tuple[tuple[str, tuple[str, ...]], ...]:
        if value is None:
            return ()
        if not src.is_named:
            raise self.fail(key, f"omit applies to joints picked by name (JointState, or 'names'), not {src.type}")
        value = self.mapping(value, key, set(src.fields), [])
        out = []
        for f, joints in value.items():
            joints = self.string_list(joints, f"{key}.{f}")
            unknown = [j for j in joints if j not in src.joints]
            if unknown:
                raise self.fail(f"{key}.{f}", f"joint(s) {unknown} are not in this entry's joints")
            out.append((f, joints))
        return tuple(out)

    def clip(self, value: Any, key: str, src: TopicFields) -> tuple[tuple[str, float, float], ...]:
        if value is None:
            return ()
        value = self.mapping(value, key, set(src.fields), [])
        out = []
        for f, bounds in value.items():
            if not isinstance(bounds, list) or len(bounds) != 2:
                raise self.fail(f"{key}.{f}", f"expected [low, high], got {bounds!r}")
            low, high = (self.number(b, f"{key}.{f}[{i}]") for i, b in enumerate(bounds))
            if not low < high:
                raise self.fail(f"{key}.{f}", f"low must be < high, got [{low}, {high}]")
            out.append((f, low, high))
        return tuple(out)

    def bounds(self, value: Any, key: str, dim: int) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) != dim:
            raise self.fail(key, f"expected a list of {dim} numbers (one per action dimension), got {value!r}")
        return tuple(self.number(v, f"{key}[{i}]") for i, v in enumerate(value))
