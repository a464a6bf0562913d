"""Live observations: the latest message of each spec topic -> one vector.

Used by every node that acts on live topics (demonstrators, the policy
server, live ingest), so that all of them build an observation the same way.

Two triggers:
  * ``synchronized``: a vector is ready when every stamped topic's latest
    message carries the same stamp, the newest seen; once per stamp. A
    simulator or a robot driver publishes all topics of one control step with
    one stamp, and this waits for all of them instead of acting on a mix of
    two steps (DDS keeps no order across topics).
  * ``latest``: ready on every message once each topic has been seen.
Unstamped types (no std_msgs/Header) count with their receive time.

Cameras (spec ``image:`` entries) are decoded on arrival by
``oil_nodes.camera.preprocess`` (the function ingest uses, so the policy sees
the pixels it trained on) and held: each observation carries the latest frame
of every camera, as-of, as ingest aligns them. A camera never completes a
synchronized step (cameras run at rates of their own, and one frame serves
several control steps); in ``latest`` mode a frame is a new observation like
any message. Until every camera has a frame, no observation is ready
(``missing_topics`` names the camera's topic); a frame older than the
camera's ``max_age_s`` is stale like a topic. Per camera the assembler keeps
the last frame's stamp and decode time (``camera_status``), which the policy
server's diagnostics report.

Frames (spec entries ``tf: {parent, child}``): messages on /tf and /tf_static
feed a ``tf.TfTree``; each frame entry is then the pose from the latest
transform of every edge on its path, as old as the oldest moving edge. A frame
whose pose has once carried a synchronized step's stamp is a part of every
step from then on (the step waits for it, as ingest takes the pose stamped at
the sample time); one stamped otherwise is taken as it is, the latest.
A /tf message may come serialized (bytes: a node's raw subscription): it is read
by offsets (cdr.LayoutReader) while its frames stay the same, and walked in full
when they change (a twelve-frame arm's /tf: 0.45 ms a message for rclpy's
objects, 80 µs with rosbags, 20 µs so).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oil_nodes.camera import FrameError, preprocess
from oil_nodes.cdr import LayoutReader
from oil_nodes.msgtypes import typestore
from oil_nodes.spec import TF_MESSAGE, TF_TOPICS, MessageError, TaskSpec
from oil_nodes.tf import NEVER_STALE, TF_COLUMNS, TfError, TfTree, pose_message

TRIGGERS = ("synchronized", "latest")


def stamp_ns(msg: Any) -> int:
    """Nanoseconds of a message's header stamp."""
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


@dataclass(frozen=True)
class Observation:
    vector: np.ndarray
    stamp_ns: int  # newest stamp among the vector's parts
    frames: Mapping[str, np.ndarray] = field(default_factory=dict)  # camera name -> its latest frame


@dataclass(frozen=True)
class CameraStatus:
    """A camera's last frame: its header stamp, when it came (receive clock) and how long decoding took."""

    stamp_ns: int
    receive_ns: int
    decode_ms: float


class ObservationAssembler:
    def __init__(self, spec: TaskSpec, trigger: str = "synchronized"):
        if trigger not in TRIGGERS:
            raise ValueError(f"observation trigger {trigger!r} is not one of {', '.join(TRIGGERS)}")
        self.spec = spec
        self.trigger = trigger
        self.latest: dict[str, Any] = {}
        self.stamps: dict[str, int] = {}
        self._stamped = {s.topic for s in spec.observation if s.has_header}
        # A frame entry joins the synchronized steps once its pose has carried a step's stamp (a
        # simulator, or robot_state_publisher, stamps /tf with the joint states' time): a step then
        # waits for its own frame, which DDS may deliver after the step's other topics.
        self._frame_topics = {s.topic for s in spec.tf_entries}
        self._last_emitted: int | None = None
        self._by_stamp: dict[int, dict[str, Any]] = {}  # synchronized: stamp -> the parts heard so far
        self.tree = TfTree(latest_only=True)
        self._tf_readers: dict[bool, LayoutReader] = {}  # static -> the reader of serialized /tf(_static)
        self._never_stale: set[str] = set()  # frame entries whose path is static
        self.cameras = {c.topic: c for c in spec.cameras}
        self.frames: dict[str, np.ndarray] = {}  # camera name -> latest frame
        self.camera_status: dict[str, CameraStatus] = {}  # camera name -> its last frame's facts

    def reset(self) -> None:
        """Forget the topics' messages (what came before activation may be long stale);
        static frames stay: /tf_static is latched, it does not come again."""
        self.latest.clear()
        self.stamps.clear()
        self._by_stamp.clear()
        self._last_emitted = None
        self.frames.clear()
        self.camera_status.clear()
        moving = TfTree(latest_only=True)
        moving.edges = {c: e for c, e in self.tree.edges.items() if e.static}
        self.tree = moving

    def add(self, topic: str, msg: Any, receive_ns: int) -> Observation | None:
        """Take one message; return the observation if this completes one. A camera
        frame that cannot be decoded raises MessageError naming the topic and field."""
        if topic in self.cameras:
            return self._add_frame(self.cameras[topic], msg, receive_ns)
        if topic in TF_TOPICS and self.spec.tf_entries:
            self.stamps[topic] = receive_ns
            moved = self._add_frames(msg, topic == "/tf_static", receive_ns)
            if self.trigger == "synchronized" and self._stamped:
                done = None
                for name in moved:
                    if name not in self._stamped and self.stamps[name] in self._step_stamps():
                        self._stamped.add(name)
                    if name in self._stamped:
                        done = self._add_synchronized(name, self.latest[name]) or done
                return done
        else:
            self.latest[topic] = msg
            self.stamps[topic] = stamp_ns(msg) if topic in self._stamped else receive_ns
        if self.trigger == "synchronized" and topic in self._stamped:
            stamp = self.stamps[topic]
            for name in self._frame_topics - self._stamped:
                if self.stamps.get(name) == stamp:  # this step's frame came before it
                    self._stamped.add(name)
                    self._by_stamp.setdefault(stamp, {})[name] = self.latest[name]
            return self._add_synchronized(topic, msg)
        if len(self.latest) < len(self.spec.observation) or len(self.frames) < len(self.cameras):
            return None
        newest = max(self.stamps.values())
        if self.trigger == "synchronized" and (any(self.stamps[t] != newest for t in self._stamped)
                                               or newest == self._last_emitted):
            return None
        self._last_emitted = newest
        return Observation(self.spec.observation_vector(self.latest), newest, dict(self.frames))

    def _add_frame(self, cam: Any, msg: Any, receive_ns: int) -> Observation | None:
        t0 = time.perf_counter()
        try:
            frame = preprocess(cam, msg)
        except FrameError as exc:
            raise MessageError(str(exc)) from None
        decode_ms = (time.perf_counter() - t0) * 1e3
        has_header = hasattr(msg, "header")
        self.frames[cam.name] = frame
        self.camera_status[cam.name] = CameraStatus(stamp_ns(msg) if has_header else receive_ns, receive_ns, decode_ms)
        if self.trigger != "latest" or len(self.latest) < len(self.spec.observation) \
                or len(self.frames) < len(self.cameras):
            return None
        return Observation(self.spec.observation_vector(self.latest), max(self.stamps.values()), dict(self.frames))

    def _add_frames(self, msg: Any, static: bool, receive_ns: int) -> list[str]:
        """Update the frame entries; the names of those whose pose moved (not static-only)."""
        if isinstance(msg, bytes):
            reader = self._tf_readers.get(static)
            if reader is None:  # one each for /tf and /tf_static: their layouts differ
                reader = self._tf_readers[static] = LayoutReader(typestore(), TF_MESSAGE, TF_COLUMNS)
            try:
                columns = reader.read(msg)
            except (ValueError, UnicodeDecodeError) as exc:  # CdrDecodeError is a ValueError
                raise MessageError(f"{'/tf_static' if static else '/tf'}: corrupt message "
                                   f"({type(exc).__name__}: {exc})") from None
            self.tree.add_columns(columns, static)
        else:
            self.tree.add_message(msg, static)
        moved = []
        for src in self.spec.tf_entries:
            try:
                pose, fresh = self.tree.lookup(*src.frames)
            except TfError:
                continue  # not all of its path known yet: missing_topics names it
            self.latest[src.topic] = pose_message(pose)
            if fresh == NEVER_STALE:
                self._never_stale.add(src.topic)
                self.stamps[src.topic] = receive_ns
            else:
                self.stamps[src.topic] = fresh
                moved.append(src.topic)
        return moved

    def _step_stamps(self) -> set[int]:
        """The stamps of the steps heard of (synchronized), complete or not."""
        return {*self._by_stamp, *((self._last_emitted,) if self._last_emitted is not None else ())}

    def _add_synchronized(self, topic: str, msg: Any, keep: int = 16) -> Observation | None:
        """Parts are matched by stamp, not just the latest of each topic: a node that falls
        behind may hear the next step's message on one topic before this step's on another,
        and this step is still complete once its last part comes. Stamps only go forward."""
        stamp = self.stamps[topic]
        if self._last_emitted is not None and stamp <= self._last_emitted:
            return None
        parts = self._by_stamp.setdefault(stamp, {})
        parts[topic] = msg
        if (len(parts) < len(self._stamped) or len(self.latest) < len(self.spec.observation)
                or len(self.frames) < len(self.cameras)):
            for old in sorted(self._by_stamp)[:-keep]:
                del self._by_stamp[old]
            return None
        self._last_emitted = stamp
        for done in [s for s in self._by_stamp if s <= stamp]:
            del self._by_stamp[done]
        return Observation(self.spec.observation_vector({**self.latest, **parts}), stamp, dict(self.frames))

    def emit_again(self) -> None:
        """The answer to the last observation went nowhere (the command writer had no
        reader yet): a copy of it with the same stamp, resent by a lock-step
        simulator, is emitted again."""
        self._last_emitted = None

    def current(self) -> Observation:
        """The latest message of every topic as one observation, whatever the trigger
        (raises MessageError while a topic has none, or a message does not fit the spec)."""
        missing = [c.topic for c in self.cameras.values() if c.name not in self.frames]
        if missing:
            raise MessageError(f"no frame yet on {', '.join(missing)}")
        return Observation(self.spec.observation_vector(self.latest), max(self.stamps.values(), default=0),
                           dict(self.frames))

    def missing_topics(self) -> list[str]:
        return ([s.topic for s in self.spec.observation if s.topic not in self.latest]
                + [c.topic for c in self.cameras.values() if c.name not in self.frames])

    def stale_topics(self, now_ns: int) -> list[str]:
        """Topics whose latest message is older than their ``max_age_s`` at ``now_ns``."""
        out = []
        for src in self.spec.observation:
            if src.max_age_s is not None and src.topic in self.stamps and src.topic not in self._never_stale:
                if now_ns - self.stamps[src.topic] > src.max_age_s * 1e9:
                    out.append(src.topic)
        for cam in self.cameras.values():
            status = self.camera_status.get(cam.name)
            if cam.max_age_s is not None and status is not None and now_ns - status.stamp_ns > cam.max_age_s * 1e9:
                out.append(cam.topic)
        return out


__all__ = ["CameraStatus", "ObservationAssembler", "Observation", "MessageError", "stamp_ns", "TRIGGERS"]
