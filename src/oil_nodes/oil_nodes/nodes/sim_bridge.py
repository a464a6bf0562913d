"""sim_bridge: a MuJoCo task behind the topics a robot has.

    ros2 run oil_nodes sim_bridge --ros-args -p task:=reacher -p mode:=lockstep

Publishes sensor_msgs/JointState on /joint_states (joint names from the
model), the task's extra observations (the reacher's /target), the frames of
the spec's cameras (sensor_msgs/Image, and CompressedImage where the spec's
type asks; rendered offscreen at each camera's rate_hz, see simmsgs.py),
std_msgs/Float64 on /reward, oil_msgs/EpisodeEvent on /episode and /clock;
takes commands on the spec's action topic (std_msgs/Float64MultiArray, clipped
to the actuator limits). A task on a robot description (any MJCF, see
oil_nodes/sim/robot.py and docs/your-robot.md) also publishes /tf
(tf2_msgs/TFMessage) of its named bodies, and takes commands as a forward
command controller (Float64MultiArray) and a joint trajectory controller
(trajectory_msgs/JointTrajectory) do; a trajectory naming a joint the robot
lacks is refused by name, and nothing of it is applied. The task is a plugin
of the entry point group oil_nodes.tasks (oil_nodes/sim/plugins.py). All
messages of one control step carry one stamp, the sim time.

Modes:
  lockstep  one control step per command, as fast as the policy answers
            (evaluation, recording)
  realtime  a timer at the control rate steps with the latest command held,
            as a robot does; a command older than command_timeout_s is
            replaced by zeros

Services: ~/reset (oil_msgs/ResetSim), ~/pause (std_srvs/SetBool),
~/step (oil_msgs/StepSim, while paused). Action: ~/evaluate (oil_msgs/Evaluate),
N seeded episodes against whatever node publishes the commands; an episode
whose command stops coming for command_timeout_s ends as "timeout".

Handshakes (nothing here takes a DDS match for readiness, except where the
match is the readiness itself):
  * lock-step sends the pending state again every resend_after_s until a
    command answers it, so a policy that was not subscribed or not yet active
    when it first went out answers the copy;
  * an evaluation starts with its first state and waits up to start_timeout_s
    for the first command (a policy still starting up), then command_timeout_s
    per step;
  * with wait_for_subscribers:=N, a ~/reset first waits until each state and
    event writer has matched N readers (wait_for_readers: per topic, as
    "topic:N", where the topics have different readers). For a reliable
    reader that only stores (a recorder) that match is the readiness: every
    later sample is delivered to it.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import rclpy
from oil_msgs.action import Evaluate
from oil_msgs.msg import EpisodeEvent, EvaluationResult
from oil_msgs.srv import ResetSim, StepSim
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool
from tf2_msgs.msg import TFMessage

from oil_nodes.nodes.rosmsg import EVENT_QOS, message_class, readers_short
from oil_nodes.nodes.runner import run_node
from oil_nodes.nodes.simmsgs import camera_topics, event_message, state_messages
from oil_nodes.sim.bridge import BridgeSession, EpisodeEnd, EpisodeStart
from oil_nodes.sim.tasks import make_task
from oil_nodes.spec import MessageError

MODES = ("lockstep", "realtime")


class SimBridge(Node):
    def __init__(self):
        super().__init__("sim_bridge")
        self.declare_parameter("task", "reacher")
        self.declare_parameter("spec", "")  # a task spec YAML; empty: the task's own
        self.declare_parameter("mode", "lockstep")
        self.declare_parameter("seed", 0)  # first seed of the bridge's own sequence
        self.declare_parameter("command_timeout_s", 2.0)
        self.declare_parameter("start_timeout_s", 60.0)  # an evaluation's first state waits this long for a policy
        self.declare_parameter("wait_for_subscribers", 0)  # a reset waits until each writer has this many readers
        self.declare_parameter("wait_for_readers", [""])  # ... or per topic, "topic:N"
        self.declare_parameter("auto_reset", False)  # start the next episode when one ends
        self.declare_parameter("start_paused", False)
        self.declare_parameter("resend_after_s", 0.25)  # lock-step: resend an unanswered state
        self.declare_parameter("label", "")  # label and source of auto-reset episodes
        self.declare_parameter("source", "")
        p = lambda name: self.get_parameter(name).value  # noqa: E731

        self.mode = p("mode")
        if self.mode not in MODES:
            raise ValueError(f"parameter mode: {self.mode!r} is not one of {', '.join(MODES)}")
        task = make_task(p("task"), p("spec") or None)
        self.spec = task.spec
        self.session = BridgeSession(task, p("seed"), p("command_timeout_s"))
        self.auto_reset = bool(p("auto_reset"))
        self.resend_after_s = float(p("resend_after_s"))
        self.start_timeout_s = float(p("start_timeout_s"))
        self.wait_for_subscribers = int(p("wait_for_subscribers"))
        self.wait_for_readers = {t: int(n) for t, _, n in (item.rpartition(":") for item in p("wait_for_readers") if item)}
        self.last_state_time = time.monotonic()
        self.paused = bool(p("start_paused"))
        self.auto_label, self.auto_source = p("label"), p("source")
        self.lock = threading.RLock()
        self.held_command = np.zeros(self.spec.action_dim)
        self.episode_done = threading.Event()
        self.last_end: EpisodeEnd | None = None
        self.evaluating = False
        self.policy_answered = False  # during an evaluation: a command has driven a step

        # Reliable with a deep history: in lock-step a slow subscriber (a
        # recorder) must not lose samples the writer has not yet delivered.
        reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.clock_pub = self.create_publisher(Clock, "/clock", reliable)
        self.joint_pub = self.create_publisher(JointState, "/joint_states", reliable)
        self.extra_pubs = {
            e.topic: self.create_publisher(message_class(e.type), e.topic, reliable) for e in task.extra_topics
        }
        self.camera_pubs = {topic: self.create_publisher(cls, topic, reliable)
                            for cam in task.cameras for topic, cls in camera_topics(cam).items()}
        self.reward_pub = self.create_publisher(Float64, self.spec.reward.topic if self.spec.reward else "/reward", reliable)
        self.event_pub = self.create_publisher(EpisodeEvent, self.spec.episodes.topic or "/episode", EVENT_QOS)
        self.tf_pubs = [self.create_publisher(TFMessage, "/tf", reliable)] if task.tf_names else []
        self.publishers_by_topic = {pub.topic_name: pub for pub in
                                    (self.clock_pub, self.joint_pub, self.reward_pub, *self.extra_pubs.values(),
                                     *self.camera_pubs.values(), *self.tf_pubs)}

        # Raw: the task reads a command's bytes itself (a robot's by offsets, faster than rclpy's objects).
        self.command_subs = [
            self.create_subscription(message_class(type_), topic, lambda msg, t=topic: self.on_command(t, msg), reliable,
                                     raw=True)
            for topic, type_ in task.command_topics().items()]
        self.create_service(ResetSim, "~/reset", self.on_reset)
        self.create_service(SetBool, "~/pause", self.on_pause)
        self.create_service(StepSim, "~/step", self.on_step)
        # The evaluate action waits for whole episodes: it lives on a side node
        # with an executor of its own (see nodes/runner.py).
        self.side_node = rclpy.create_node("sim_bridge_evaluate", context=self.context)
        # One evaluation at a time: two would start and end each other's episodes.
        self.evaluation_claimed = threading.Lock()
        ActionServer(self.side_node, Evaluate, f"{self.get_fully_qualified_name()}/evaluate", self.execute_evaluate,
                     goal_callback=self.on_evaluate_goal, cancel_callback=lambda _: CancelResponse.ACCEPT,
                     callback_group=ReentrantCallbackGroup())
        if self.mode == "realtime":
            self.create_timer(self.spec.period_s, self.on_tick)
        else:
            self.create_timer(0.1, self.on_resend_check)
        if self.auto_reset:
            self.start_episode(None, self.auto_label, self.auto_source)
        self.get_logger().info(
            f"task {task.name} ({task.origin}) in {self.mode} mode at {self.spec.rate_hz:g} Hz; "
            f"commands on {', '.join(task.command_topics())}"
            + "".join(f"; camera {c.name} {c.width}x{c.height} {c.channels} every {task.camera_every(c)} step(s) "
                      f"on {', '.join(camera_topics(c))}" for c in task.cameras))

    # ---- episodes ------------------------------------------------------------

    def start_episode(self, seed, label, source) -> EpisodeStart:
        with self.lock:
            self.end_episode("stopped")
            start = self.session.reset(seed, label, source)
            self.held_command = np.zeros(self.spec.action_dim)
            self.publish_event(EpisodeEvent.START, start)
            self.publish_state()
            return start

    def end_episode(self, outcome: str) -> None:
        end = self.session.stop(outcome)
        if end is not None:
            self.finish(end)

    def finish(self, end: EpisodeEnd) -> None:
        self.publish_event(EpisodeEvent.END, end)
        self.last_end = end
        self.episode_done.set()
        if self.auto_reset and end.outcome != "stopped" and not self.evaluating:
            self.start_episode(None, self.auto_label, self.auto_source)

    def advance(self, action: np.ndarray) -> None:
        """One control step with ``action``, published; the caller holds the lock."""
        reward, end = self.session.step(action)
        self.publish_state(reward)
        if end is not None:
            self.finish(end)

    # ---- publishing ------------------------------------------------------------

    def publish_state(self, reward: float | None = None, resend: bool = False) -> None:
        """Publish the state of this control step (``resend``: the observation
        topics again, same stamp, for a policy that never got them)."""
        # /tf only while someone reads it: ten transforms a step are the most costly message to
        # build and send, and a lock-step loop whose policy does not read them need not wait on them.
        with_tf = bool(self.tf_pubs) and self.tf_pubs[0].get_subscription_count() > 0
        for topic, msg in state_messages(self.session.task, self.session.stamp_ns, reward,
                                         self.reward_pub.topic_name, with_clock=not resend, with_tf=with_tf):
            self.publishers_by_topic[topic].publish(msg)
        self.last_state_time = time.monotonic()
        if not resend:
            self.session.state_published()

    def on_resend_check(self) -> None:
        """Lock-step: send the pending state again until a command answers it
        (a policy not yet subscribed or not yet active missed it)."""
        with self.lock:
            if (self.session.running and not self.paused and self.session.unanswered > 0
                    and time.monotonic() - self.last_state_time > self.resend_after_s):
                self.publish_state(resend=True)

    def publish_event(self, kind: int, ep: EpisodeStart | EpisodeEnd) -> None:
        if kind == EpisodeEvent.END:
            self.get_logger().info(
                f"episode {ep.episode} (seed {ep.seed}) {ep.outcome} after {ep.steps} steps, return {ep.episode_return:.2f}")
        self.event_pub.publish(event_message(kind, ep, self.spec.task))

    # ---- callbacks ---------------------------------------------------------------

    def on_command(self, topic: str, msg) -> None:
        try:
            action = self.session.task.clip_action(self.session.task.command_vector(topic, msg))
        except (MessageError, ValueError) as exc:
            self.get_logger().error(f"command on {topic} refused: {exc}", throttle_duration_sec=1.0)
            return
        with self.lock:
            self.held_command = action
            self.session.note_command()
            latest = self.session.answers_latest_state()
            if self.mode == "lockstep" and latest and self.session.running and not self.paused:
                self.policy_answered = True
                self.advance(action)

    def on_tick(self) -> None:
        with self.lock:
            if self.paused or not self.session.running:
                return
            if self.session.command_overdue():
                if self.evaluating:
                    self.end_episode("timeout")
                    return
                self.held_command = np.zeros(self.spec.action_dim)
            self.advance(self.held_command)

    def on_reset(self, request: ResetSim.Request, response: ResetSim.Response):
        short = self.readers_missing()
        if short:
            response.success, response.message = False, f"not started: {short}"
            self.get_logger().error(response.message)
            return response
        start = self.start_episode(request.seed if request.use_seed else None, request.label, request.source)
        response.success, response.seed, response.episode = True, start.seed, start.episode
        response.message = f"episode {start.episode} started with seed {start.seed}"
        return response

    def readers_missing(self) -> str:
        """Wait until every state and event writer has matched its wanted readers (wait_for_subscribers,
        or its topic's wait_for_readers); what is short."""
        writers = [self.clock_pub, self.joint_pub, self.reward_pub, self.event_pub, *self.extra_pubs.values(),
                   *self.camera_pubs.values()]
        wanted = {w: self.wait_for_readers.get(w.topic_name, self.wait_for_subscribers) for w in writers}
        # /tf is for whoever listens (a recorder of the spec's topics does not): waited for only where named.
        wanted.update({w: self.wait_for_readers.get(w.topic_name, 0) for w in self.tf_pubs})
        return readers_short(wanted, self.start_timeout_s)

    def on_pause(self, request: SetBool.Request, response: SetBool.Response):
        with self.lock:
            self.paused = bool(request.data)
        response.success, response.message = True, "paused" if self.paused else "running"
        return response

    def on_step(self, request: StepSim.Request, response: StepSim.Response):
        with self.lock:
            if not self.paused:
                response.success, response.message = False, "not paused: pause first (~/pause)"
            elif not self.session.running:
                response.success, response.message = False, "no episode running: reset first (~/reset)"
            else:
                n = 0
                while n < request.steps and self.session.running:
                    self.advance(self.held_command)
                    n += 1
                response.success, response.message = True, f"stepped {n} control step(s)"
            response.control_step = self.session.task.steps
        return response

    def on_evaluate_goal(self, goal) -> GoalResponse:
        if not self.evaluation_claimed.acquire(blocking=False):  # released when that evaluation ends
            self.get_logger().warning(f"evaluate goal for policy {goal.policy_id!r} refused: an evaluation is running")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def execute_evaluate(self, goal_handle):
        try:
            return self._evaluate(goal_handle)
        finally:
            self.evaluation_claimed.release()

    def _evaluate(self, goal_handle):
        goal = goal_handle.request
        task = self.session.task
        n = goal.num_episodes or 10
        saved_limit, saved_timeout = task.max_episode_steps, self.session.command_timeout_s
        if goal.max_episode_steps:
            task.max_episode_steps = goal.max_episode_steps
        if goal.command_timeout_s > 0:
            self.session.command_timeout_s = goal.command_timeout_s
        timeout_used = self.session.command_timeout_s
        self.evaluating, self.policy_answered = True, False
        ends: list[EpisodeEnd] = []
        try:
            for i in range(n):
                e = self.evaluate_episode(goal.first_seed + i, f"evaluate:{goal.policy_id}", goal_handle, first=i == 0)
                if goal_handle.is_cancel_requested:  # an episode it cut short is not counted
                    goal_handle.canceled()
                    return Evaluate.Result(success=False, message=f"canceled after {len(ends)} episode(s)",
                                           result=self.evaluation_result(goal.policy_id, ends))
                ends.append(e)
                goal_handle.publish_feedback(Evaluate.Feedback(
                    episodes_done=len(ends), episodes_total=n, last_seed=e.seed, last_return=e.episode_return,
                    last_length=e.steps, last_outcome=e.outcome))
        finally:
            self.evaluating = False
            task.max_episode_steps, self.session.command_timeout_s = saved_limit, saved_timeout
        result = self.evaluation_result(goal.policy_id, ends)
        timeouts = sum(e.outcome == "timeout" for e in ends)
        goal_handle.succeed()
        message = (f"{n} episode(s): mean return {result.mean_return:.2f}, normalized {result.normalized_score:.1f}"
                   + (f"; {timeouts} timed out: no command for {timeout_used:g} s" if timeouts else ""))
        if not self.policy_answered:
            message += f" (no policy answered: not one command in {self.start_timeout_s:g} s)"
        return Evaluate.Result(success=timeouts == 0, message=message, result=result)

    def evaluate_episode(self, seed: int, source: str, goal_handle, first: bool = False) -> EpisodeEnd:
        self.episode_done.clear()
        self.start_episode(seed, "", source)
        while not self.episode_done.wait(0.005):
            if goal_handle.is_cancel_requested:  # let go at once: the client's retry must find the bridge free
                with self.lock:
                    self.session.unanswered = 0  # given up as unanswered, as a timeout is
                    self.end_episode("stopped")
                continue
            # Until the evaluation's first command, the policy may still be starting up.
            timeout = self.start_timeout_s if first and not self.policy_answered else None
            if self.mode == "lockstep" and self.session.command_overdue(timeout):
                with self.lock:
                    self.end_episode("timeout")
        return self.last_end

    def evaluation_result(self, policy_id: str, ends: list[EpisodeEnd]) -> EvaluationResult:
        returns = np.array([e.episode_return for e in ends], dtype=np.float64)
        mean = float(returns.mean()) if ends else math.nan
        msg = EvaluationResult(
            policy_id=policy_id, task=self.spec.task, seeds=[e.seed for e in ends], returns=returns.tolist(),
            lengths=[e.steps for e in ends], outcomes=[e.outcome for e in ends], mean_return=mean,
            std_return=float(returns.std()) if ends else math.nan,
            normalized_score=float(self.session.task.normalized_score(mean)) if ends else math.nan)
        msg.header.stamp = self.get_clock().now().to_msg()
        return msg

    def shutdown(self) -> None:
        with self.lock:
            self.auto_reset = False
            self.end_episode("stopped")


def main(args=None):
    return run_node(SimBridge, args)


if __name__ == "__main__":
    main()
