"""The simulator's messages: what `sim_bridge` publishes for a control step and
an episode event, built in one place so that the corpus writer
(``nodes/corpora.py``), which writes bags without DDS, puts the very same
messages into its bags.
"""

from __future__ import annotations

from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from oil_msgs.msg import EpisodeEvent
from oil_nodes.nodes.rosmsg import message_class, set_fields, time_msg
from oil_nodes.sim.bridge import EpisodeEnd, EpisodeStart


def state_messages(task, stamp_ns: int, reward: float | None = None, reward_topic: str = "/reward",
                   with_clock: bool = True) -> list[tuple[str, object]]:
    """(topic, message) of one control step, in publishing order: the clock, the
    reward that step earned (if given), the task's extra observation topics, then
    /joint_states last (a subscriber has a complete step once it arrives)."""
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
    names, pos, vel, eff = task.joint_state()
    js = JointState(name=list(names), position=pos.tolist(), velocity=vel.tolist(), effort=eff.tolist())
    js.header.stamp = stamp
    out.append(("/joint_states", js))
    return out


def event_message(kind: int, ep: EpisodeStart | EpisodeEnd, task_name: str) -> EpisodeEvent:
    """The START or END marker of an episode, stamped with its sim time."""
    msg = EpisodeEvent(event=kind, episode=ep.episode, task=task_name, label=ep.label, source=ep.source, seed=ep.seed)
    msg.header.stamp = time_msg(ep.stamp_ns)
    if kind == EpisodeEvent.END:
        msg.outcome, msg.steps, msg.episode_return = ep.outcome, ep.steps, ep.episode_return
    return msg
