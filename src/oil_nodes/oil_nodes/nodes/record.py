"""record: write live topics into a rosbag2 bag (.mcap or .db3), as `ros2 bag record` does.

    ros2 run oil_nodes record --ros-args -p output:=bags/run1 -p task:=reacher

rosbag2 is not on PyPI, so this records with rosbags. By default it records
the topics of a task spec: observations (cameras too), action, reward and episode events.
Messages are stored as they came off the wire (CDR), each topic's message
definition embedded. Log time: the receive time on the node clock; with
``use_sim_time:=true`` the sim time at which the message was published, by
its source timestamp (bagio.SimTimeOrderer), so that a command recorded in
lock-step carries the time of the state it answers however far the recorder
falls behind. Ctrl-C or SIGTERM closes the bag; it gets
its final name only then. Every ``flush_period_s`` (0.5 s) what was recorded is
put on disk whole, so a recorder killed outright (SIGKILL, power loss) leaves in
``.<output>.partial/`` a bag that ``ingest --recover`` reads up to the last flush.
"""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from oil_nodes import msgtypes
from oil_nodes.atomic import write_error
from oil_nodes.bagio import BagWriter, SimTimeOrderer, header_stamp_ns, typestore_with
from oil_nodes.nodes.rosmsg import message_class
from oil_nodes.nodes.runner import run_node
from oil_nodes.sim.tasks import config_path
from oil_nodes.spec import EPISODE_EVENT, TaskSpec


def oil_msg_files() -> dict[str, Path]:
    share = Path(get_package_share_directory("oil_msgs")) / "msg"
    return {f"oil_msgs/msg/{p.stem}": p for p in share.glob("*.msg")}


def installed_definition(msgtype: str) -> str | None:
    """The .msg text of an installed interface package's type (share/<pkg>/msg/<Name>.msg), or None."""
    package, _, name = msgtype.split("/")
    try:
        path = Path(get_package_share_directory(package)) / "msg" / f"{name}.msg"
    except (LookupError, ValueError):  # PackageNotFoundError is a LookupError
        return None
    return path.read_text() if path.is_file() else None


def recording_typestore(types: list[str], spec: TaskSpec | None):
    """Jazzy's types and oil_msgs', the spec's own custom types, and the definitions
    of installed packages for the other types to record (and what those refer to), so
    that the bag embeds every definition it needs."""
    from rosbags.typesys import get_types_from_msg

    store = typestore_with(oil_msg_files())
    for name, text in (spec.custom_types() if spec else {}).items():
        store.register({k: v for k, v in get_types_from_msg(text, name).items() if k not in store.fielddefs})
    pending = [t for t in types if t not in store.fielddefs]
    while pending:
        name = pending.pop()
        text = installed_definition(name) if name not in store.fielddefs else None
        if text is None:
            continue  # BagWriter.add_topic names the topic whose type has no definition
        store.register(get_types_from_msg(text, name))
        pending += [ref for ref in msgtypes.direct_refs(name, store) if ref not in store.fielddefs]
    return store


def spec_topics(spec: TaskSpec) -> dict[str, str]:
    topics = {**spec.input_topics(), **spec.camera_topics()}
    topics[spec.action.topic] = spec.action.type
    if spec.reward:
        topics[spec.reward.topic] = spec.reward.type
    if spec.episodes.topic:
        topics[spec.episodes.topic] = EPISODE_EVENT
    return topics


class Recorder(Node):
    def __init__(self, name: str = "record", overrides: dict | None = None):
        super().__init__(name, parameter_overrides=[Parameter(k, value=v) for k, v in (overrides or {}).items()])
        self.declare_parameter("output", "")
        self.declare_parameter("storage", "mcap")  # or sqlite3
        self.declare_parameter("compression", "none")  # mcap chunks: none, zstd or lz4
        self.declare_parameter("task", "")  # record a task's spec topics ...
        self.declare_parameter("spec", "")  # ... or a spec file's
        self.declare_parameter("extra_topics", [""])  # and/or these, as "topic:pkg/msg/Type"
        self.declare_parameter("flush_period_s", 0.5)  # at most this much is lost to a SIGKILL
        self.declare_parameter("allow_outside_types", False)  # the spec's .msg files from outside its folder
        p = lambda name: self.get_parameter(name).value  # noqa: E731

        if not p("output"):
            raise ValueError("parameter output: the bag directory to write is required")
        spec_file = p("spec") or (config_path(p("task")) if p("task") else "")
        spec = TaskSpec.load(spec_file, allow_outside_types=p("allow_outside_types")) if spec_file else None
        topics = spec_topics(spec) if spec else {}
        for item in p("extra_topics"):
            if item:
                topic, _, msgtype = item.partition(":")
                if not msgtype:
                    raise ValueError(f"parameter extra_topics: {item!r} is not 'topic:pkg/msg/Type'")
                topics[topic] = msgtype
        if not topics:
            raise ValueError("parameter task, spec or extra_topics: which topics to record")
        self.flush_period = float(p("flush_period_s"))
        if not self.flush_period > 0:
            raise ValueError(f"parameter flush_period_s: must be > 0 s, got {self.flush_period}")
        # One thread owns the bag (sqlite3 handles stay in the thread that made
        # them) and does the disk work, so callbacks only queue.
        self.bag = BagWriter(p("output"), p("storage"), recording_typestore(list(topics.values()), spec),
                             p("compression"))
        self.queue: queue.Queue = queue.Queue()
        self.writer_error: Exception | None = None
        stamped_topics = {topic: self.bag.add_topic(topic, msgtype) for topic, msgtype in topics.items()}
        self.topics = topics
        self.writer = threading.Thread(target=self.write_loop, daemon=True)
        self.writer.start()
        self.sim_time = bool(self.get_parameter("use_sim_time").value)
        self.orderer = SimTimeOrderer() if self.sim_time else None
        # Keep every sample until it is taken: a recorder that falls behind
        # slows the publisher (reliable flow control) instead of losing data.
        qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
        # /tf_static is latched, as rosbag2 records it: the static frames published before we started.
        latched = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        for topic, msgtype in topics.items():
            stamped = stamped_topics[topic]
            self.create_subscription(message_class(msgtype), topic,
                                     lambda cdr, info, t=topic, s=stamped: self.on_message(t, s, cdr, info),
                                     latched if topic == "/tf_static" else qos, raw=True)
        if self.sim_time and "/clock" not in topics:  # sim time ticks order the unstamped topics
            self.create_subscription(Clock, "/clock", lambda cdr, info: self.on_message(None, True, cdr, info), qos, raw=True)
        self.get_logger().info(f"recording {len(topics)} topic(s) into {p('output')} ({p('storage')})")

    def on_message(self, topic: str | None, stamped: bool, cdr: bytes, info) -> None:
        if self.orderer is None:
            self.queue.put([(topic, self.get_clock().now().nanoseconds, cdr)])
        else:
            stamp = (header_stamp_ns(cdr) or None) if stamped else None  # stamp 0: "now", no time of its own
            self.queue.put((int(info["source_timestamp"]), topic, stamp, cdr))

    def write_loop(self) -> None:
        try:
            self.bag.open()
            flushed = time.monotonic()
            while True:
                try:
                    item = self.queue.get(timeout=self.flush_period)
                except queue.Empty:  # nothing new: the flush below still puts the last ones on disk
                    item = []
                if item is None:
                    break
                ready = item if self.orderer is None or not item else self.orderer.push(*item)
                for topic, log_ns, cdr in ready:
                    self.bag.write(topic, log_ns, cdr)
                if time.monotonic() - flushed >= self.flush_period:
                    self.bag.flush()
                    flushed = time.monotonic()
            if self.orderer is not None:
                for topic, log_ns, cdr in self.orderer.flush():
                    self.bag.write(topic, log_ns, cdr)
            self.bag.close()
        except Exception as exc:  # reported by shutdown(); the bag keeps no final name
            # What was flushed stays in the partial folder (a full disk must not delete an hour's
            # recording): ingest --recover reads it, as after a kill.
            self.writer_error = exc
            self.finished = True  # stop now (a full disk), not at Ctrl-C with the queue grown meanwhile

    def shutdown(self) -> None:
        self.queue.put(None)
        self.writer.join()
        if self.writer_error is not None:
            raise RuntimeError(f"{write_error(self.bag.path, self.writer_error, 'bag')}; what was recorded until "
                               f"then is in {self.bag.partial} (ingest --recover reads it)")
        counts = ", ".join(f"{t} {n}" for t, n in self.bag.counts.items())
        self.get_logger().info(f"wrote {self.bag.path}: {counts}")


def main(args=None):
    return run_node(Recorder, args)


if __name__ == "__main__":
    main()
