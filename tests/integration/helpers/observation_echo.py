"""Test peer: builds the spec's observation from live topics and sends it back.

Run as a separate process by test_dds.py. Subscribes to the spec's
observation topics and to oil_msgs/EpisodeEvent on /episode; publishes the
spec-built observation (Float64MultiArray on /oil_test/observation) whenever
every topic has been seen, and answers each EpisodeEvent with an
oil_msgs/EvaluationResult whose returns hold that observation's sum.
"""

import sys

import rclpy
from oil_msgs.msg import EpisodeEvent, EvaluationResult
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from oil_nodes.nodes.rosmsg import message_class
from oil_nodes.spec import TaskSpec


class ObservationEcho(Node):
    def __init__(self, spec: TaskSpec):
        super().__init__("observation_echo")
        self.spec = spec
        self.latest = {}
        self.obs_pub = self.create_publisher(Float64MultiArray, "/oil_test/observation", 10)
        self.result_pub = self.create_publisher(EvaluationResult, "/oil_test/result", 10)
        for src in spec.observation:
            self.create_subscription(message_class(src.type), src.topic, self.on_message(src.topic), 10)
        self.create_subscription(EpisodeEvent, "/episode", self.on_event, 10)
        self.get_logger().info("ready")

    def on_message(self, topic):
        def callback(msg):
            self.latest[topic] = msg
            if len(self.latest) == len(self.spec.observation):
                self.obs_pub.publish(Float64MultiArray(data=self.spec.observation_vector(self.latest).tolist()))
        return callback

    def on_event(self, event: EpisodeEvent):
        obs = self.spec.observation_vector(self.latest) if len(self.latest) == len(self.spec.observation) else []
        self.result_pub.publish(EvaluationResult(
            policy_id=f"echo:{event.label}", task=event.task, seeds=[event.seed],
            returns=[float(sum(obs))], lengths=[event.steps + 1], outcomes=[event.outcome]))


def main():
    rclpy.init()
    node = ObservationEcho(TaskSpec.load(sys.argv[1]))
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
