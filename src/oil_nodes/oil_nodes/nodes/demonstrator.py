"""demonstrator: a controller of known quality, acting like a policy node.

    ros2 run oil_nodes demonstrator --ros-args -p task:=reacher -p level:=expert
    ros2 run oil_nodes demonstrator --ros-args -p task:=hopper -p level:=snapshot:hopper_sac/snapshot_0003.safetensors

Builds each observation from the task spec's topics (the same code the policy
server uses), computes a command and publishes it on the spec's action topic.
``level``: for the bundled tasks' analytic demonstrators one of expert,
biased, low_gain, delayed, noisy, random, or ``skill:<0..1>`` (a
learning-history knob from about random to the expert); for any task
``random`` (uniform in the actuator box) or ``snapshot:<learner>/<file>``, a
learner snapshot under the ``snapshots`` directory acting with its sampled
actions (what the locomotion corpora hold, sim/paper_corpora.py). It can be
changed while running (``ros2 param set /demonstrator level ...``).
Each episode START event on the episodes topic reseeds it, so a seeded
episode is the same every time.
"""

from __future__ import annotations

from oil_msgs.msg import EpisodeEvent
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from oil_nodes.nodes.rosmsg import TF_STATIC_QOS, CommandBytes, message_class, readers_short
from oil_nodes.nodes.runner import run_node
from oil_nodes.observe import ObservationAssembler
from oil_nodes.sim.paper_corpora import make_actor
from oil_nodes.sim.tasks import expert_config
from oil_nodes.spec import TF_TOPICS, TaskSpec


class DemonstratorNode(Node):
    def __init__(self):
        super().__init__("demonstrator")
        self.declare_parameter("task", "reacher")
        self.declare_parameter("level", "expert")
        self.declare_parameter("seed", 0)
        self.declare_parameter("snapshots", "learners")  # where snapshot:<learner>/<file> levels are
        self.declare_parameter("wait_for_subscribers", 0)  # start answering once the command writer has this many readers
        p = lambda name: self.get_parameter(name).value  # noqa: E731

        self.task_name, self.seed, self.snapshots = p("task"), int(p("seed")), p("snapshots")
        # A camera task's demonstrators act on its privileged expert spec (the target point).
        self.spec = TaskSpec.load(expert_config(self.task_name))
        self.demonstrator = self.make(p("level"))
        self.assembler = ObservationAssembler(self.spec, "synchronized")
        self.add_on_set_parameters_callback(self.on_parameters)

        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        # Episode events first: when an event and an observation wait together,
        # the executor takes the event, so a new episode starts reset.
        self.create_subscription(EpisodeEvent, self.spec.episodes.topic or "/episode", self.on_event, reliable)
        for topic, msgtype in self.spec.input_topics().items():  # a frame entry's are /tf and /tf_static
            self.create_subscription(message_class(msgtype), topic, lambda msg, topic=topic: self.on_observation(topic, msg),
                                     TF_STATIC_QOS if topic == "/tf_static" else reliable,
                                     raw=topic in TF_TOPICS)  # the assembler reads /tf's bytes itself, faster
        # The spec's command type (Float64MultiArray, or a JointTrajectory of one point: the arm's), serialized.
        self.command_bytes = CommandBytes(self.spec)
        self.command_pub = self.create_publisher(self.command_bytes.command_class, self.spec.action.topic, reliable)
        # Before the node spins, so that no reader misses a command; states that come meanwhile wait in the queue.
        short = readers_short({self.command_pub: int(p("wait_for_subscribers"))}, 60.0)
        if short:
            raise TimeoutError(short)
        self.get_logger().info(f"{self.task_name} demonstrator at level {p('level')}")

    def make(self, level: str):
        return make_actor(self.task_name, level, self.spec, self.seed, self.snapshots)

    def on_parameters(self, params) -> SetParametersResult:
        for param in params:
            if param.name == "level":
                try:
                    self.demonstrator = self.make(param.value)
                except (KeyError, ValueError) as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
                self.get_logger().info(f"level {param.value}")
            elif param.name in ("task", "seed", "snapshots"):
                return SetParametersResult(successful=False, reason=f"{param.name} is fixed at start")
        return SetParametersResult(successful=True)

    def on_event(self, event: EpisodeEvent) -> None:
        if event.event == EpisodeEvent.START:
            self.demonstrator.reset(event.seed)

    def on_observation(self, topic: str, msg) -> None:
        obs = self.assembler.add(topic, msg, self.get_clock().now().nanoseconds)
        if obs is not None:
            action = self.demonstrator.act(obs.vector)
            self.command_pub.publish(self.command_bytes(action))
            if self.command_pub.get_subscription_count() == 0:
                self.assembler.emit_again()  # the command is lost: answer the state's resent copy


def main(args=None):
    return run_node(DemonstratorNode, args)


if __name__ == "__main__":
    main()
