"""TaskSpec: the validated spec, loaded from a file, YAML or plain data, and the vectors it defines."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from oil_nodes.camera import CameraSpec
from oil_nodes.spec.fields import TF_MESSAGE, TF_TOPICS, ActionSpec, EpisodeSpec, MessageError, ObservationSource, RewardSpec
from oil_nodes.spec.keys import SpecError
from oil_nodes.spec.parse import SpecParser

# libyaml's loader where PyYAML has it: the same documents, about ten times faster.
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def load_yaml(text: str) -> Any:
    return yaml.load(text, Loader=_YAML_LOADER)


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
    # Cameras: observation keys of their own beside the vector (not in obs_dim).
    cameras: tuple[CameraSpec, ...] = ()
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    # ---- loading ------------------------------------------------------

    @classmethod
    def load(cls, path: str | Path, bag_definitions: Mapping[str, str] | None = None,
             allow_outside_types: bool = False) -> TaskSpec:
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
                  bag_definitions: Mapping[str, str] | None = None, allow_outside_types: bool = False) -> TaskSpec:
        try:
            data = load_yaml(text)
        except yaml.YAMLError as exc:
            raise SpecError(f"task spec {source}: not valid YAML: {exc}") from None
        return cls.from_dict(data, source=source, base_dir=base_dir, bag_definitions=bag_definitions,
                             allow_outside_types=allow_outside_types)

    @classmethod
    def from_dict(cls, data: Any, source: str = "<dict>", base_dir: Path | None = None,
                  bag_definitions: Mapping[str, str] | None = None, allow_outside_types: bool = False) -> TaskSpec:
        return cls(**SpecParser(source, base_dir, bag_definitions, allow_outside_types).parse(data))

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

    def relative_index(self) -> list[int] | None:
        """Where in the observation vector each action dimension's reference is (``action.relative_to``),
        or None for absolute actions."""
        if not self.action.relative_to:
            return None
        names = self.observation_names()
        return [names.index(n) for n in self.action.relative_to]

    def observation_topics(self) -> list[str]:
        return [s.topic for s in self.observation]

    def input_topics(self) -> dict[str, str]:
        """The topics the observation is read from, {topic: type}: each entry's, and
        /tf and /tf_static for the frames' poses."""
        out = {s.topic: s.type for s in self.observation if not s.is_tf}
        if any(s.is_tf for s in self.observation):
            out.update({t: TF_MESSAGE for t in TF_TOPICS})
        return out

    def camera_topics(self) -> dict[str, str]:
        """The cameras' topics, {topic: type}."""
        return {c.topic: c.type for c in self.cameras}

    def camera(self, name: str) -> CameraSpec:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"task {self.task}: no camera {name!r} (cameras: {[c.name for c in self.cameras]})")

    @property
    def tf_entries(self) -> list[ObservationSource]:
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

    def differences(self, other: TaskSpec) -> list[str]:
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
        mine, theirs = ({c.name: c for c in s.cameras} for s in (self, other))
        if mine.keys() != theirs.keys():
            out.append(f"cameras: {sorted(mine)} != {sorted(theirs)}")
        for name in sorted(mine.keys() & theirs.keys()):
            a, b = mine[name], theirs[name]
            for k in ("topic", "type", "height", "width", "channels", "crop"):
                if getattr(a, k) != getattr(b, k):
                    out.append(f"camera {name}: {k} {getattr(a, k)} != {getattr(b, k)}")
        if self.action.low != other.action.low or self.action.high != other.action.high:
            out.append(
                f"action limits: {self.action.low}..{self.action.high} != "
                f"{other.action.low}..{other.action.high}"
            )
        return out
