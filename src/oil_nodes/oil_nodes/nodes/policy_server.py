"""policy_server: a trained checkpoint commands a robot (or the simulator) over ROS.

    ros2 run oil_nodes policy_server --ros-args -p checkpoint:=policy.safetensors

A managed (lifecycle) node: configure loads the checkpoint and wires the
topics its task spec names, activate starts commanding, deactivate stops
with the safe command. With ``autostart`` (the default) it configures and
activates itself at start; with ``autostart:=false`` a lifecycle manager (or
``ros2 lifecycle set``) drives it.

Each cycle builds the observation from the live topics (the assembler the
demonstrators and live ingest use), normalises it, infers the deterministic
action and publishes it on the spec's command topic, clipped to the spec's
limits, plus oil_msgs/PolicyDiagnostics on ~/diagnostics. A cycle runs on
every new observation (``mode: observation``) or on a timer at the control
rate from the latest one (``mode: timer``). A missing, wrong-sized,
non-finite or stale observation gives the safe command (``hold`` the last
command, ``zero``, or ``none``) and a throttled warning; in observation mode a
watchdog also sends it when observations stop coming. ~/load
(oil_msgs/LoadPolicy) swaps in another checkpoint between two cycles; a
failed load keeps the old policy. Anyone on the domain may call it, so it
loads only files in the starting checkpoint's directory or ``load_directories``
(symlinks followed: one that leads out is refused), of at most ``load_max_mb``.
With ``shadow`` the actions go to ~/shadow_command instead, and the recorded commands on the spec's command
topic (a bag replayed) are compared with them, per dimension.

Cameras (the spec's ``image:`` entries): each camera topic is subscribed with
sensor-data QoS (best effort, the last few frames; ``camera_reliable:=true``
for reliable, as a replayed bag needs), each frame decoded on arrival by
oil_nodes.camera.preprocess (the pixels ingest stored), and the policy acts on
the vector and every camera's latest frame; a frame older than its camera's
max_age_s is stale. Diagnostics give each camera's frame age and decode time.
"""

from __future__ import annotations

import math
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import rclpy
from oil_msgs.msg import PolicyDiagnostics
from oil_msgs.srv import LoadPolicy
from rclpy.clock import JumpThreshold
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from oil_nodes.checkpoint import Checkpoint, CheckpointError, allowed_checkpoint
from oil_nodes.nodes.rosmsg import STATUS_QOS, TF_STATIC_QOS, CommandBytes, message_class, readers_short, time_msg
from oil_nodes.nodes.runner import run_node
from oil_nodes.observe import TRIGGERS, ObservationAssembler
from oil_nodes.serving import INVALID, MISSING, OK, SAFE_COMMANDS, STALE, ActionComparison, CommandGuard, PolicyMismatch
from oil_nodes.spec import TF_TOPICS, MessageError, SpecError, TaskSpec

MODES = ("observation", "timer")
# Reliable, and nothing dropped while the node falls behind (the writer is slowed instead).
KEEP_EVERY = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)


class PolicyServer(LifecycleNode):
    def __init__(self):
        super().__init__("policy_server")
        self.declare_parameter("checkpoint", "")
        self.declare_parameter("spec", "")  # the task spec this robot speaks; empty: the checkpoint's own
        self.declare_parameter("allow_outside_types", False)  # the spec's .msg files from outside its folder
        self.declare_parameter("mode", "observation")  # or timer
        self.declare_parameter("trigger", "synchronized")  # how topics make one observation (observe.py)
        self.declare_parameter("safe_command", "hold")  # hold, zero or none
        self.declare_parameter("stale_periods", 3.0)  # an observation older than this many periods is stale
        self.declare_parameter("device", "cpu")  # cpu, cuda or auto
        # torch's CPU threads for inference (0: torch's default, one per core). One answers a single
        # observation fastest on a busy machine: measured with a 128x128 camera on 2 loaded cores,
        # 8.5 ms a cycle on one thread and 220 ms on two (they wait for each other).
        self.declare_parameter("inference_threads", 1)
        self.declare_parameter("autostart", True)
        self.declare_parameter("command_reliable", True)  # ros2_control's forward controllers subscribe reliably
        self.declare_parameter("command_depth", 1)
        # Activation first waits until the command writer has matched this many readers (the robot's
        # controller and a recorder, say), so that no reader misses the first commands.
        self.declare_parameter("wait_for_subscribers", 0)
        # Observations best effort (sensor data QoS: matches any publisher) or reliable, every one
        # kept until taken (a replayed bag, whose every message counts; matches reliable publishers only).
        self.declare_parameter("observation_reliable", False)
        self.declare_parameter("camera_reliable", False)  # camera topics: sensor-data QoS unless true
        self.declare_parameter("diagnostics_every", 1)  # publish diagnostics every n-th cycle (and on every problem)
        self.declare_parameter("shadow", False)
        self.declare_parameter("warn_every_s", 2.0)
        # ~/load takes paths from any node on the domain: only files in the starting checkpoint's
        # directory or these, symlinks followed, and no larger than load_max_mb.
        self.declare_parameter("load_directories", [""])
        self.declare_parameter("load_max_mb", 1024.0)

        self.guard: CommandGuard | None = None
        self.active = False
        self.subscriptions_made: list = []  # by configure
        self.timer = None  # by activate
        self.cycles = 0
        self.loads = 0
        self.last_cycle_ns = 0
        self.comparison: ActionComparison | None = None
        # Shadow: header stamp -> when its newest part was published (DDS source timestamp).
        self.published_ns: dict[int, int] = {}
        self.last_warning: dict[str, float] = {}
        # Shutdown comes from the main thread while cycles run in the executor's: once the safe
        # command is out, no cycle may publish after it.
        self.cycle_lock = threading.Lock()
        # ~/load runs on a node of its own, so that loading a checkpoint never holds up a cycle.
        self.side_node = rclpy.create_node("policy_server_loader", context=self.context)
        self.side_executor = SingleThreadedExecutor
        self.side_node.create_service(LoadPolicy, f"{self.get_fully_qualified_name()}/load", self.on_load)
        # Time going back (a simulator restarted, sim time from 0 again) makes every new stamp look
        # older than the last one used; forget the old run's messages, as tf2 clears its buffer.
        self.time_jump = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(seconds=-0.5), on_clock_change=False),
            post_callback=lambda _jump: self.on_time_back())
        if self.param("autostart"):
            self.trigger_configure()
            if self.guard is None:
                raise RuntimeError("policy_server: configure failed (see the error above)")
            self.trigger_activate()

    def param(self, name: str):
        return self.get_parameter(name).value

    def now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    # ---- lifecycle ------------------------------------------------------------------

    def load_checkpoint(self, path: str) -> Checkpoint:
        if not path:
            raise CheckpointError("parameter checkpoint: no checkpoint given (-p checkpoint:=policy.safetensors)")
        import torch

        if int(self.param("inference_threads")) > 0:
            torch.set_num_threads(int(self.param("inference_threads")))
        device = self.param("device")
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        return Checkpoint.load(path, device=device)

    def on_configure(self, state) -> TransitionCallbackReturn:
        log = self.get_logger()
        try:
            mode, trigger = self.param("mode"), self.param("trigger")
            if mode not in MODES:
                raise ValueError(f"parameter mode: {mode!r} is not one of {', '.join(MODES)}")
            if trigger not in TRIGGERS:
                raise ValueError(f"parameter trigger: {trigger!r} is not one of {', '.join(TRIGGERS)}")
            if self.param("safe_command") not in SAFE_COMMANDS:
                raise ValueError(f"parameter safe_command: {self.param('safe_command')!r} is not one of "
                                 f"{', '.join(SAFE_COMMANDS)}")
            checkpoint = self.load_checkpoint(self.param("checkpoint"))
            spec = (TaskSpec.load(self.param("spec"), allow_outside_types=self.param("allow_outside_types"))
                    if self.param("spec") else checkpoint.spec)
            self.guard = CommandGuard(spec, checkpoint, self.param("safe_command"), float(self.param("stale_periods")))
            # A custom type needs its interface package built and sourced: say which is missing.
            self.command_bytes = CommandBytes(spec)
            self.command_class = self.command_bytes.command_class
            observation_classes = {topic: message_class(t) for topic, t in spec.input_topics().items()}
            camera_classes = {topic: message_class(t) for topic, t in spec.camera_topics().items()}
        except (CheckpointError, PolicyMismatch, SpecError, ValueError, LookupError) as exc:
            log.error(str(exc))
            return TransitionCallbackReturn.FAILURE
        self.spec = spec
        self.mode = mode
        self.assembler = ObservationAssembler(spec, trigger)
        self.diagnostics_every = max(1, int(self.param("diagnostics_every")))
        self.warn_every_s = float(self.param("warn_every_s"))
        shadow = bool(self.param("shadow"))
        command_qos = QoSProfile(depth=max(1, int(self.param("command_depth"))),
                                 reliability=ReliabilityPolicy.RELIABLE if self.param("command_reliable")
                                 else ReliabilityPolicy.BEST_EFFORT)
        self.command_pub = self.create_publisher(self.command_class, "~/shadow_command" if shadow else spec.action.topic,
                                                 command_qos)
        self.diagnostics_pub = self.create_publisher(PolicyDiagnostics, "~/diagnostics", STATUS_QOS)
        observation_qos = KEEP_EVERY if self.param("observation_reliable") else qos_profile_sensor_data
        # Frames are big and only the newest counts: a short queue, best effort unless asked otherwise.
        # Made before the vector's: when a step's frame and its joint states wait together, the
        # executor takes the frame first, so the step acts on its own frame.
        camera_qos = (QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE) if self.param("camera_reliable")
                      else qos_profile_sensor_data)
        for topic, cls in camera_classes.items():
            self.subscriptions_made.append(self.create_subscription(
                cls, topic, lambda msg, info, topic=topic: self.on_message(topic, msg, info), camera_qos))
        for topic, cls in observation_classes.items():
            qos = TF_STATIC_QOS if topic == "/tf_static" else observation_qos
            self.subscriptions_made.append(self.create_subscription(
                cls, topic, lambda msg, info, topic=topic: self.on_message(topic, msg, info), qos,
                raw=topic in TF_TOPICS))  # the assembler reads /tf's bytes itself, faster
        self.comparison = None
        if shadow:  # made last: the executor serves an observation before a command that waits with it
            self.comparison = ActionComparison(spec.action_dim)
            self.subscriptions_made.append(self.create_subscription(
                self.command_class, spec.action.topic, self.on_recorded, KEEP_EVERY))
        log.info(f"configured: policy {checkpoint.policy_id} ({checkpoint.algorithm}) for {spec.task}, "
                 f"{mode} mode, {'shadow: actions on ~/shadow_command' if shadow else 'commands on ' + spec.action.topic}")
        return TransitionCallbackReturn.SUCCESS

    def on_time_back(self) -> None:
        with self.cycle_lock:
            if getattr(self, "assembler", None) is not None:  # made by configure
                self.assembler.reset()
            self.last_cycle_ns = self.now_ns()
        self.get_logger().warning("time went back (a restarted simulator?): earlier messages forgotten")

    def on_activate(self, state) -> TransitionCallbackReturn:
        short = readers_short({self.command_pub: int(self.param("wait_for_subscribers"))}, 60.0)
        if short:
            self.get_logger().error(f"not activated: {short}")
            return TransitionCallbackReturn.FAILURE
        self.assembler.reset()  # what came before activation may be long stale
        self.last_cycle_ns = self.now_ns()
        # Timer mode: the control loop. Observation mode: a watchdog for observations that stop.
        self.timer = self.create_timer(self.spec.period_s, self.on_tick if self.mode == "timer" else self.on_watchdog)
        self.active = True
        self.get_logger().info("active: commanding")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self.stop_commanding("deactivated")
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self.release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self.shutdown()
        return TransitionCallbackReturn.SUCCESS

    def stop_commanding(self, why: str) -> None:
        with self.cycle_lock:
            if not self.active:
                return
            self.active = False
            self.destroy_timer(self.timer)
            self.timer = None
            decision = self.guard.fallback(why)
            if decision.command is not None:
                self.command_pub.publish(self.command_message(decision.command))
            self.publish_diagnostics(decision, "inactive")
        sent = "sent nothing" if decision.command is None else f"sent the safe command ({self.guard.safe_command})"
        self.get_logger().info(f"inactive ({why}): {sent}")

    def command_message(self, command) -> bytes:
        """The command as the action topic's type, serialized: a JointTrajectory's one point a
        control period ahead (its stamp 0: start now); another stamped type stamped with the time now."""
        stamp = self.get_clock().now().to_msg() if self.command_bytes.stamped else None
        return self.command_bytes(command, stamp)

    def release(self) -> None:
        for sub in self.subscriptions_made:
            self.destroy_subscription(sub)
        self.subscriptions_made = []
        self.destroy_publisher(self.command_pub)
        self.destroy_publisher(self.diagnostics_pub)
        self.guard = None

    def shutdown(self) -> None:
        """Ctrl-C or SIGTERM: stop with the safe command, and say how the shadow comparison went."""
        if self.guard is None:
            return
        self.stop_commanding("shutting down")
        if self.comparison is not None:
            self.comparison.flush()
            self.get_logger().info("shadow comparison: " + self.comparison.table(self.spec.action.names()))

    # ---- cycles ---------------------------------------------------------------------

    def on_message(self, topic: str, msg, info) -> None:
        now = self.now_ns()
        try:
            obs = self.assembler.add(topic, msg, now)
        except MessageError as exc:
            obs, problem = None, str(exc)
        else:
            problem = ""
        if self.comparison is not None and topic in self.assembler.stamps:  # the vector's topics pair commands
            stamp = self.assembler.stamps[topic]
            self.published_ns[stamp] = max(self.published_ns.get(stamp, 0), info["source_timestamp"])
            while len(self.published_ns) > 256:
                del self.published_ns[next(iter(self.published_ns))]
        if problem:
            if self.active:
                self.cycle(None, now, problem, INVALID, self.assembler.stamps.get(topic, 0))
            return
        if obs is not None and self.active and self.mode == "observation":
            self.cycle(obs, now)

    def on_tick(self) -> None:
        now = self.now_ns()
        missing = self.assembler.missing_topics()
        if missing:
            return self.cycle(None, now, f"no message yet on {', '.join(missing)}", MISSING)
        try:
            obs = self.assembler.current()
        except MessageError as exc:
            return self.cycle(None, now, str(exc), INVALID)
        self.cycle(obs, now)

    def on_watchdog(self) -> None:
        now = self.now_ns()
        if now - self.last_cycle_ns <= self.guard.stale_ns:
            return
        missing = self.assembler.missing_topics()
        if missing:
            self.cycle(None, now, f"no message yet on {', '.join(missing)}", MISSING)
        else:
            self.cycle(None, now, f"no new observation for {(now - self.last_cycle_ns) / 1e9:.3f} s", STALE)

    def cycle(self, obs, now: int, problem: str = "", kind: str = "", stamp_ns: int = 0) -> None:
        with self.cycle_lock:
            if self.active:
                self._cycle(obs, now, problem, kind, stamp_ns)

    def _cycle(self, obs, now: int, problem: str, kind: str, stamp_ns: int) -> None:
        self.last_cycle_ns = now
        if not problem:
            stale = self.assembler.stale_topics(now)
            if stale:
                problem, kind = f"stale topics (older than their max_age_s): {', '.join(stale)}", STALE
        decision = self.guard.decide(obs, now, problem, kind, stamp_ns)
        if decision.command is not None:
            self.command_pub.publish(self.command_message(decision.command))
            if self.comparison is None and self.command_pub.get_subscription_count() == 0:
                self.assembler.emit_again()  # the command is lost: answer the state's resent copy
        if self.comparison is not None and (obs is not None or kind == INVALID):  # not the watchdog's cycles
            # What the policy would do, late or not: the comparison is of actions, not of delivery.
            usable = obs is not None and obs.vector.shape == (self.spec.obs_dim,) and np.isfinite(obs.vector).all()
            action = decision.command if decision.status == OK else (self.guard.policy_command(obs) if usable else None)
            self.comparison.predicted(self.published_ns.get(obs.stamp_ns if obs is not None else stamp_ns, 0), action)
        self.cycles += 1
        if decision.status != OK:
            self.warn(kind or "policy", f"{decision.status}: {decision.reason}")
        if decision.status != OK or self.cycles % self.diagnostics_every == 0:
            self.publish_diagnostics(decision, decision.status)

    def warn(self, kind: str, text: str) -> None:
        """At most one warning per kind of problem every warn_every_s (rclpy's throttle is per call site,
        so one problem would hide another)."""
        now = time.monotonic()
        if now - self.last_warning.get(kind, -math.inf) >= self.warn_every_s:
            self.last_warning[kind] = now
            self.get_logger().warning(text)

    def publish_diagnostics(self, decision, status: str) -> None:
        c = self.guard.counters
        msg = PolicyDiagnostics(
            policy_id=self.guard.policy_id, observation_stamp=time_msg(decision.observation_stamp_ns),
            inference_time_ms=decision.inference_ms, status=status, reason=decision.reason,
            commands_published=c.commands_published, safe_commands=c.safe_commands,
            stale_observations=c.stale_observations, invalid_observations=c.invalid_observations,
            missing_topics=c.missing_topics, no_commands=c.no_commands, policy_loads=self.loads)
        msg.header.stamp = self.get_clock().now().to_msg()
        if self.spec.cameras:
            now = self.get_clock().now().nanoseconds
            status = [self.assembler.camera_status.get(c.name) for c in self.spec.cameras]
            msg.camera_names = [c.name for c in self.spec.cameras]
            msg.camera_age_ms = [(now - s.stamp_ns) / 1e6 if s else math.nan for s in status]
            msg.camera_decode_ms = [s.decode_ms if s else math.nan for s in status]
            msg.camera_stamp = [time_msg(s.stamp_ns if s else 0) for s in status]
            # A checksum of the pixels acted on, to check against the frames ingest wrote (cheap: ~20 us).
            msg.camera_crc32 = [zlib.crc32(self.assembler.frames[c.name]) if c.name in self.assembler.frames else 0
                                for c in self.spec.cameras]
        if self.comparison is not None:
            msg.compared_commands = self.comparison.count
            msg.action_error_mean_abs = self.comparison.mean_abs.tolist()
        self.diagnostics_pub.publish(msg)

    def on_recorded(self, msg, info) -> None:
        """Shadow mode: a recorded command pairs with the policy's action for the observation
        published before it (serving.ActionComparison)."""
        try:
            recorded = self.spec.action_vector(msg)
        except MessageError as exc:
            self.warn("recorded", f"recorded command: {exc}")
            return
        self.comparison.recorded(info["source_timestamp"], recorded)

    # ---- swapping policies ------------------------------------------------------------

    def on_load(self, request: LoadPolicy.Request, response: LoadPolicy.Response) -> LoadPolicy.Response:
        guard = self.guard
        if guard is None:
            response.success, response.message = False, "not configured: configure first (it loads -p checkpoint)"
            return response
        try:
            t0 = time.perf_counter()
            directories = [Path(self.param("checkpoint")).parent, *(d for d in self.param("load_directories") if d)]
            path = allowed_checkpoint(request.checkpoint_path, directories, int(self.param("load_max_mb") * 2**20),
                                      "; parameter load_directories adds more")
            checkpoint = self.load_checkpoint(str(path))
            guard.swap(checkpoint)
        except (CheckpointError, PolicyMismatch) as exc:
            response.success, response.message, response.policy_id = False, str(exc), guard.policy_id
            self.get_logger().error(f"load refused, still serving {guard.policy_id}: {exc}")
            return response
        self.loads += 1
        response.success, response.policy_id = True, checkpoint.policy_id
        response.message = f"serving {checkpoint.policy_id} ({(time.perf_counter() - t0) * 1e3:.0f} ms to load)"
        self.get_logger().info(response.message)
        return response


def main(args=None):
    return run_node(PolicyServer, args)


if __name__ == "__main__":
    main()
