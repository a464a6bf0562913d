"""The simulator's messages: what `sim_bridge` publishes for a control step and
an episode event, built in one place so that the corpus writer
(``nodes/corpora.py``), which writes bags without DDS, puts the very same
messages into its bags.

Cameras: the spec's ``image:`` entries are rendered at the camera's own rate
(every ``task.camera_every(cam)`` control steps, counted from the episode's
first state, which always has a frame: the target moved at the reset). Each
frame goes out as sensor_msgs/Image on the raw topic and, where the spec's
type is CompressedImage, also compressed (JPEG; PNG for 16-bit depth) on the
spec's topic. The raw topic is the spec's topic with a trailing
``/compressed`` removed (image_transport's naming); a compressed topic not
named so gets no raw twin.
"""

from __future__ import annotations

import weakref

import numpy as np
from geometry_msgs.msg import TransformStamped
from oil_msgs.msg import EpisodeEvent
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CompressedImage, Image, JointState
from std_msgs.msg import Float64
from tf2_msgs.msg import TFMessage

from oil_nodes.cdr import CdrTemplate
from oil_nodes.msgtypes import typestore
from oil_nodes.nodes.rosmsg import message_class, set_fields, time_msg
from oil_nodes.sim.bridge import EpisodeEnd, EpisodeStart
from oil_nodes.spec import JOINT_STATE, TF_MESSAGE

COMPRESSED = "sensor_msgs/msg/CompressedImage"
ENCODINGS = {"rgb": "rgb8", "mono": "mono8", "depth": "16UC1"}


def camera_topics(cam) -> dict[str, type]:
    """{topic: message class} that sim_bridge publishes a spec camera's frames on."""
    if cam.type != COMPRESSED:
        return {cam.topic: Image}
    out = {cam.topic: CompressedImage}
    if cam.topic.endswith("/compressed"):
        out[cam.topic[: -len("/compressed")]] = Image
    return out


def camera_messages(task, stamp, resend: bool = False) -> list[tuple[str, object]]:
    """(topic, message) of the frames due at this control step (all of them when ``resend``:
    a policy that missed the state also missed its frames)."""
    from oil_nodes.camera import compressed_fields, image_fields

    out: list[tuple[str, object]] = []
    for cam in task.cameras:
        if not resend and task.steps % task.camera_every(cam):
            continue
        frame = task.render(cam)
        for topic, cls in camera_topics(cam).items():
            if cls is Image:
                msg = Image(**image_fields(frame, ENCODINGS[cam.channels]))
            else:
                msg = CompressedImage(**compressed_fields(frame, "png" if cam.channels == "depth" else "jpeg"))
            msg.header.stamp, msg.header.frame_id = stamp, f"{cam.name}_camera"
            out.append((topic, msg))
    return out


# A task's /tf and /joint_states keep their layout (frame and joint names) from step to step, so
# each is serialized once per task and a control step writes only its numbers (cdr.CdrTemplate).
# Building and converting the message objects took more than half of the Panda's message time
# over ROS (a ten-transform TFMessage 125 µs in rclpy; a JointState 60-75 µs a publish against
# 22 µs for its bytes).
_TEMPLATES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # task -> {msgtype: CdrTemplate}
_TF_FIELDS = ("transforms.header.stamp.sec", "transforms.header.stamp.nanosec",
              *(f"transforms.transform.translation.{c}" for c in "xyz"),
              *(f"transforms.transform.rotation.{c}" for c in "wxyz"))
_JOINT_STATE_FIELDS = ("header.stamp.sec", "header.stamp.nanosec", "position", "velocity", "effort")


def _template(task, msgtype: str, fields: tuple[str, ...], build) -> CdrTemplate:
    """The task's template for ``msgtype``, made from ``build()`` (a message object) the first time."""
    templates = _TEMPLATES.setdefault(task, {})
    if msgtype not in templates:
        templates[msgtype] = CdrTemplate(typestore(), msgtype, serialize_message(build()), fields)
    return templates[msgtype]


def tf_message(task, stamp) -> bytes | None:
    """The task's /tf bodies (a robot description's ``tf.bodies``, then the task's ``tf_objects``)
    as one serialized TFMessage; None if it has none."""
    names = task.tf_names
    if not names:
        return None

    def build():
        msg = TFMessage(transforms=[TransformStamped() for _ in names])
        for t, (parent, child) in zip(msg.transforms, names):
            t.header.frame_id, t.child_frame_id = parent, child
        return msg

    pos, quat = task.tf_poses()
    n = len(names)
    return _template(task, TF_MESSAGE, _TF_FIELDS, build).fill(
        dict(zip(_TF_FIELDS, (np.full(n, stamp.sec), np.full(n, stamp.nanosec), *pos.T, *quat.T))))


def joint_state_message(task, stamp) -> bytes:
    """The task's joints as one serialized JointState (the model's names, in its order)."""
    names, pos, vel, eff = task.joint_state()

    def build():
        n = len(names)
        return JointState(name=list(names), position=[0.0] * n, velocity=[0.0] * n, effort=[0.0] * n)

    return _template(task, JOINT_STATE, _JOINT_STATE_FIELDS, build).fill(
        dict(zip(_JOINT_STATE_FIELDS, ([stamp.sec], [stamp.nanosec], pos, vel, eff))))


def state_messages(task, stamp_ns: int, reward: float | None = None, reward_topic: str = "/reward",
                   with_clock: bool = True, with_tf: bool = True) -> list[tuple[str, object]]:
    """(topic, message) of one control step, in publishing order: the clock, the
    reward that step earned (if given), the task's extra observation topics, the
    camera frames due, /tf (the robot's bodies and the task's objects), then
    /joint_states last (a subscriber has a complete step once it arrives). /tf and
    /joint_states come serialized (bytes), the rest as message objects.
    ``with_clock`` False: a resend of the step; ``with_tf`` False: no /tf."""
    stamp = time_msg(stamp_ns)
    out: list[tuple[str, object]] = []
    if with_clock:
        out.append(("/clock", Clock(clock=stamp)))
    if reward is not None:
        out.append((reward_topic, Float64(data=reward)))
    extras = task.extra_messages()
    for extra in task.extra_topics:
        msg = set_fields(message_class(extra.type)(), extras[extra.topic])
        msg.header.stamp, msg.header.frame_id = stamp, extra.frame_id
        out.append((extra.topic, msg))
    out += camera_messages(task, stamp, resend=not with_clock)
    tf = tf_message(task, stamp) if with_tf else None
    if tf is not None:
        out.append(("/tf", tf))
    out.append(("/joint_states", joint_state_message(task, stamp)))
    return out


def event_message(kind: int, ep: EpisodeStart | EpisodeEnd, task_name: str) -> EpisodeEvent:
    """The START or END marker of an episode, stamped with its sim time."""
    msg = EpisodeEvent(event=kind, episode=ep.episode, task=task_name, label=ep.label, source=ep.source, seed=ep.seed)
    msg.header.stamp = time_msg(ep.stamp_ns)
    if kind == EpisodeEvent.END:
        msg.outcome, msg.steps, msg.episode_return = ep.outcome, ep.steps, ep.episode_return
    return msg
