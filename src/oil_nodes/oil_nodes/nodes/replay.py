"""replay: publish a bag's messages on their topics with their original timing.

    ros2 run oil_nodes replay --ros-args -p bag:=bags/reacher_mixed_mcap -p rate:=2.0 -p clock:=true

What `ros2 bag play` does (rosbag2 is not on PyPI): every message of the
chosen topics is published as recorded (serialized bytes, not re-encoded) at
its log time scaled by ``rate``. With ``clock``, /clock carries the bag's log
time before each message, so nodes with ``use_sim_time`` see the recording's
time (as ``ros2 bag play --clock``). ``loop`` starts over at the end, with
/clock continuing forward. The node exits when the bag is done (unless
looping). On a full ROS 2 install ``ros2 bag play`` serves the same purpose.

The subscribers already there get the whole bag: after ``start_delay_s`` the
first message waits until every topic has a subscriber and each writer has
matched every subscriber the graph shows on its topic, and at the end the node
waits for reliable readers to acknowledge the last messages before it exits
(each wait at most 5 s).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from rosgraph_msgs.msg import Clock

from oil_nodes.nodes.rosmsg import message_class, time_msg
from oil_nodes.nodes.runner import run_node

MATCH_TIMEOUT_S = 5.0  # the longest the start waits for subscribers to appear and match
ACK_TIMEOUT_S = 5.0  # the longest the end waits for readers to acknowledge the last messages


class Replay(Node):
    def __init__(self):
        super().__init__("replay")
        self.declare_parameter("bag", "")
        self.declare_parameter("rate", 1.0)
        self.declare_parameter("loop", False)
        self.declare_parameter("clock", False)
        self.declare_parameter("topics", [""])  # only these; empty: all
        self.declare_parameter("start_delay_s", 0.5)  # lets subscribers match before the first message
        self.declare_parameter("wait_for_subscribers", False)  # first wait until every topic has one
        p = lambda name: self.get_parameter(name).value  # noqa: E731

        self.bag = Path(p("bag"))
        if not p("bag") or not self.bag.exists():
            raise ValueError(f"parameter bag: {p('bag')!r} is not a bag")
        self.rate = float(p("rate"))
        if self.rate <= 0:
            raise ValueError(f"parameter rate: must be > 0, got {self.rate}")
        self.loop, self.clock, self.delay = bool(p("loop")), bool(p("clock")), float(p("start_delay_s"))
        self.wait_for_subscribers = bool(p("wait_for_subscribers"))
        wanted = {t for t in p("topics") if t}
        self.reader = AnyReader([self.bag])
        self.reader.open()
        self.connections = [c for c in self.reader.connections if not wanted or c.topic in wanted]
        missing = wanted - {c.topic for c in self.connections}
        if missing:
            raise ValueError(f"bag {self.bag}: no topic {sorted(missing)}")
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.pubs = {c.topic: self.create_publisher(message_class(c.msgtype), c.topic, qos) for c in self.connections}
        self.clock_pub = self.create_publisher(Clock, "/clock", qos) if self.clock else None
        self.finished = False
        self.published = 0
        self.stop = threading.Event()
        self.worker = threading.Thread(target=self.play, daemon=True)
        self.worker.start()
        self.get_logger().info(f"replaying {len(self.connections)} topic(s) of {self.bag} at {self.rate:g}x")

    def play(self) -> None:
        try:
            writers = [*self.pubs.values(), *([self.clock_pub] if self.clock_pub else [])]
            while self.wait_for_subscribers and any(pub.get_subscription_count() == 0 for pub in writers):
                if self.stop.wait(0.05):
                    return
            if self.stop.wait(self.delay) or not self.match_known_readers(writers):
                return
            offset = 0
            while not self.stop.is_set():
                first = last = None
                start = time.monotonic()
                for conn, t, raw in self.reader.messages(connections=self.connections):
                    first = t if first is None else first
                    wait = start + (t - first) / 1e9 / self.rate - time.monotonic()
                    if wait > 0 and self.stop.wait(wait):
                        return
                    if self.clock_pub is not None and t != last:
                        self.clock_pub.publish(Clock(clock=time_msg(t + offset)))
                    last = t
                    self.pubs[conn.topic].publish(bytes(raw))
                    self.published += 1
                if not self.loop or first is None:
                    break
                offset += last - first + 1  # /clock keeps going forward across loops
            # A reader that fell behind still gets the rest: a reliable writer resends
            # until acknowledged, but only while this process lives.
            for pub in writers if not self.stop.is_set() else []:
                pub.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S))
        finally:
            self.get_logger().info(f"replayed {self.published} message(s)")
            self.finished = True

    def match_known_readers(self, writers) -> bool:
        """Wait (up to MATCH_TIMEOUT_S) until every topic has a subscriber in the graph and
        each writer has matched every subscriber the graph shows on its topic; False if
        stopped meanwhile.

        A reliable writer delivers every later sample to a reader it has matched, so this
        is readiness for the subscribers that are there or starting when the replay starts
        (a shadow policy server, live ingest). A topic nobody reads, or a reader that never
        matches (one asking for transient-local durability), holds the start back only
        that long."""
        def unready(pub) -> bool:
            in_graph = self.count_subscribers(pub.topic_name)
            return not in_graph or pub.get_subscription_count() < in_graph

        deadline = time.monotonic() + MATCH_TIMEOUT_S
        while any(unready(pub) for pub in writers):
            if time.monotonic() > deadline:
                break
            if self.stop.wait(0.01):
                return False
        return True

    def shutdown(self) -> None:
        self.stop.set()
        self.worker.join(timeout=5.0)
        self.reader.close()


def main(args=None):
    return run_node(Replay, args)


if __name__ == "__main__":
    main()
