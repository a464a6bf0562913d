"""MuJoCo tasks behind robot-shaped state: joints, extra topics, rewards, a clock.

A task wraps a gymnasium MuJoCo v5 environment (``gymnasium.make(id).unwrapped``:
the published model XML and reward definition, without the TimeLimit wrapper;
the episode length is kept here). It exposes what a robot would publish:

* ``joint_state()``: names, positions, velocities, efforts of the robot joints
  (from the model; hidden joints such as the reacher's target slides are not
  robot joints and are left out);
* ``extra_messages()``: the task's other observation topics (the reacher's
  target point), as field path -> value;
* ``latest_messages()``: both, and the spec's frames (``tf:``) from the task's
  /tf, as message-like objects with the attributes the ROS messages have, so
  ``task.spec.observation_vector(task.latest_messages())`` is the observation,
  built by the same code the policy server runs on live topics.
  ``observation()`` is that.

Every task is a plugin of the entry point group ``oil_nodes.tasks``
(``plugins.py``; ``make_task`` looks it up there). The gymnasium ones here are
rows of ``TASKS`` (a table, not if-chains), each one ``TaskDef``, one spec YAML
in ``config/`` and one ``GymnasiumTask`` class at the end of this module; a task
on any MJCF with a robot description is a ``RobotTask`` (``robot.py``, the Panda
in ``arm.py``). ``TaskBase`` holds what both kinds publish. Two suites here:

* ``bundled`` (reacher, inverted_double_pendulum): analytic demonstrators
  (``demonstrators.py``), the small bags in ``bags/``, quick tests and the demo;
  their normalized score uses measured random and analytic-expert returns.
* ``locomotion`` (hopper, walker2d, halfcheetah, ant): the papers' benchmarks.
  Their experts are online-learner snapshots (``benchmarks/learners.py``), and
  the spec-assembled observation is exactly gymnasium's observation vector, so
  returns compare with the literature. Their normalized score is D4RL's: 0 at
  D4RL's random and 100 at D4RL's expert reference return (the figures D4RL
  gives for the gym v2 tasks; v5 has the same model XML and rewards).
  The planar walkers' root joints (``rootx``, ``rootz`` slides and ``rooty``
  hinge) are model joints and come on ``/joint_states`` like the others. The
  Ant's floating base (a free joint, with a quaternion) comes as
  ``nav_msgs/Odometry`` on ``/odom`` (pose in the world frame, twist in the
  torso frame, as REP 105 has it) plus ``geometry_msgs/TwistStamped`` on
  ``/torso/velocity`` (the same twist in the world frame), because gymnasium's
  observation holds the world-frame linear and the torso-frame angular velocity.

Time: ``sim_time`` counts physics steps since construction (times the model
timestep), so it never runs backwards, across resets too (MuJoCo's
``data.time`` restarts at 0 on every reset; ours does not).

This module does not import rclpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from oil_nodes.sim.plugins import TaskPlugin
from oil_nodes.sim.render import FrameRenderer, SimCamera
from oil_nodes.spec import JOINT_STATE, MessageError, TaskSpec, checked_vector
from oil_nodes.tf import TfError, TfTree, pose_message

PACKAGE = "oil_nodes"


# --------------------------------------------------------------------------
# The task table.


def _body_point(body: str) -> Callable[[Any], dict[str, float]]:
    """An extra topic that publishes a body's world position as point.x/y/z."""

    def read(env: Any) -> dict[str, float]:
        x, y, z = env.data.body(body).xpos
        return {"point.x": float(x), "point.y": float(y), "point.z": float(z)}

    return read


def _free_joint(env: Any, joint: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(position, quaternion w x y z, world linear velocity, body angular
    velocity) of a free joint, straight from qpos and qvel (MuJoCo's free-joint
    qvel is linear in the world frame, angular in the body frame)."""
    j = env.model.joint(joint)
    qa, va = int(j.qposadr[0]), int(j.dofadr[0])
    q, v = env.data.qpos, env.data.qvel
    return q[qa:qa + 3].copy(), q[qa + 3:qa + 7].copy(), v[va:va + 3].copy(), v[va + 3:va + 6].copy()


def _rotation(quat: np.ndarray) -> np.ndarray:
    import mujoco

    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)  # body -> world


def _odometry(env: Any, joint: str) -> dict[str, Any]:
    """nav_msgs/Odometry of the floating base: pose in the world, twist in the body frame."""
    pos, quat, lin_world, ang_body = _free_joint(env, joint)
    lin_body = _rotation(quat).T @ lin_world
    out: dict[str, Any] = {"child_frame_id": "torso"}
    for axis, p, lb, ab in zip("xyz", pos, lin_body, ang_body):
        out[f"pose.pose.position.{axis}"] = float(p)
        out[f"twist.twist.linear.{axis}"] = float(lb)
        out[f"twist.twist.angular.{axis}"] = float(ab)
    for axis, value in zip("wxyz", quat):
        out[f"pose.pose.orientation.{axis}"] = float(value)
    return out


def _world_twist(env: Any, joint: str) -> dict[str, float]:
    """geometry_msgs/TwistStamped of the floating base in the world frame."""
    _, quat, lin_world, ang_body = _free_joint(env, joint)
    ang_world = _rotation(quat) @ ang_body
    out = {}
    for axis, lw, aw in zip("xyz", lin_world, ang_world):
        out[f"twist.linear.{axis}"] = float(lw)
        out[f"twist.angular.{axis}"] = float(aw)
    return out


def deserialize(raw: bytes, msgtype: str, topic: str) -> Any:
    """A serialized message as rosbags' object (the fields by the message's names); MessageError
    naming the topic if the bytes are not one."""
    from oil_nodes.msgtypes import typestore

    try:
        return typestore().deserialize_cdr(raw, msgtype)
    except Exception as exc:  # rosbags raises several types for corrupt messages
        raise MessageError(f"{topic}: not a {msgtype} ({type(exc).__name__}: {exc})") from None


@dataclass(frozen=True)
class ExtraTopic:
    """A task-specific observation topic besides /joint_states."""

    topic: str
    type: str
    read: Callable[[Any], dict[str, float]]  # env -> {field path: value}
    frame_id: str = "world"


@dataclass(frozen=True)
class TaskDef:
    """One row of the task table.

    ``random_return`` and ``expert_return`` are measured in-process by
    ``benchmarks/levels_bench.py`` (uniform-random actions and the
    analytic expert, 100 seeded episodes each, seeds 0..99); they define the
    normalized score (0 = random, 100 = expert). ``published`` holds returns
    reported for the same gymnasium model, so a reader can see the expert is
    a real expert.
    """

    name: str
    env_id: str
    max_episode_steps: int
    random_return: float
    expert_return: float
    hidden_joints: tuple[str, ...] = ()  # model joints that are not the robot's
    extras: tuple[ExtraTopic, ...] = ()
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    published: Mapping[str, float] = field(default_factory=dict)
    notes: str = ""
    suite: str = "bundled"  # "bundled" or "locomotion" (see the module docstring)
    cameras: tuple[SimCamera, ...] = ()  # what the spec's image entries may name
    # geom -> (radius m, rgba): a non-colliding marker drawn larger for the cameras (physics unchanged)
    camera_markers: Mapping[str, tuple[float, tuple[float, float, float, float]]] = field(default_factory=dict)
    # The config whose observation the demonstrators act on, where it is not the task's own:
    # a camera task's expert is privileged (it reads the target its policy must see).
    expert_spec: str = ""


# Published returns, for a reader to compare the expert with (same model XML):
#   [TD3]    Fujimoto et al. 2018, "Addressing Function Approximation Error in
#            Actor-Critic Methods", Table 1 (max average return over 10 trials,
#            gym v1 envs; columns TD3, DDPG, Our DDPG, PPO, TRPO, ACKTR, SAC).
#   [nnabla] sony/nnabla-rl TD3 reproduction on v2 envs (best mean score).
#   [jax]    tesslerc/TD3-JAX README, v2 envs, best policy per run, 10 seeds.
#   [minari] farama-minari/Reacher-v5-SAC-simple (stable-baselines3 SAC on
#            Reacher-v5, Hugging Face model card).
#   [gym]    the reward_threshold gymnasium registers for the v5 env.
# v5 differs from v1/v2 in small ways: Reacher-v5 charges the distance after
# the physics step (v2: before); InvertedDoublePendulum-v5 pays no alive bonus
# on the terminal step.
TASKS: dict[str, TaskDef] = {
    "reacher": TaskDef(
        name="reacher",
        env_id="Reacher-v5",
        max_episode_steps=50,
        # Measured by benchmarks/levels_bench.py, seeds 0..99.
        random_return=-42.789,
        expert_return=-3.507,
        hidden_joints=("target_x", "target_y"),
        extras=(ExtraTopic("/target", "geometry_msgs/msg/PointStamped", _body_point("target")),),
        published={
            "TD3 [TD3]": -3.60,
            "SAC [TD3]": -4.44,
            "ACKTR [TD3]": -4.26,
            "Our DDPG [TD3]": -4.01,
            "TD3 [nnabla]": -3.274,
            "TD3 [jax]": -4.0,
            "SAC [minari]": -5.13,
            "reward_threshold [gym]": -3.75,
        },
        notes="2-joint planar arm (gear 200, armature 1), target uniform in a "
        "0.2 m disc, reward -|fingertip - target| - |a|^2 (the v5 code's control "
        "weight is 1), 50 steps at 50 Hz.",
    ),
    # The reacher with its target only in the camera image: the spec's vector has the joints
    # alone, so a policy must find the target in the top-down frame. The model, the
    # physics, the reward and the demonstrators are the reacher's; /target is still
    # published (the privileged expert acts on it, and a bag then also serves a
    # state-based policy for comparison), but the camera task's spec leaves it out.
    "reacher_camera": TaskDef(
        name="reacher_camera",
        env_id="Reacher-v5",
        max_episode_steps=50,
        random_return=-42.789,  # the reacher's: same model, reward and demonstrators
        expert_return=-3.507,
        hidden_joints=("target_x", "target_y"),
        extras=(ExtraTopic("/target", "geometry_msgs/msg/PointStamped", _body_point("target")),),
        # Straight down on the arena's centre: at MuJoCo's 45 degree field of view
        # 0.56 m up sees +-0.23 m, the arm's reach (0.21 m) and the target disc (0.2 m).
        cameras=(SimCamera("top", lookat=(0.0, 0.0, 0.0), distance=0.56),),
        # The target sphere (r 9 mm) is a pixel or two at 32x32; 2 cm and full red it is three to four.
        camera_markers={"target": (0.02, (1.0, 0.0, 0.0, 1.0))},
        expert_spec="reacher",
        notes="the reacher (same model and reward) with a fixed top-down camera; "
        "its spec observes the joints and the image, not the target point.",
    ),
    "inverted_double_pendulum": TaskDef(
        name="inverted_double_pendulum",
        env_id="InvertedDoublePendulum-v5",
        max_episode_steps=1000,
        random_return=46.602,
        expert_return=9359.882,
        published={
            "TD3 [TD3]": 9337.47,
            "DDPG [TD3]": 9355.52,
            "SAC [TD3]": 8487.15,
            "TD3 [nnabla]": 9359.346,
            "TD3 [jax]": 9350.6,
            "reward_threshold [gym]": 9100.0,
            # 1000 x (10 alive - (1.2 - 2)^2 tip-height penalty), poles upright.
            "upper bound": 9360.0,
        },
        notes="cart with two hinged poles, one cart force (gear 500), "
        "terminates when the tip drops below 1 m, 1000 steps at 20 Hz.",
    ),
}


# D4RL's reference returns (Fu et al. 2020, the D4RL code's REF_MIN_SCORE and
# REF_MAX_SCORE for the gym v2 tasks): the locomotion tasks' random_return and
# expert_return, so their normalized score is D4RL's.
# TD3's Table 1 (max average return over 10 trials, gym v1) is given beside.
TASKS.update({
    "hopper": TaskDef(
        name="hopper",
        env_id="Hopper-v5",
        max_episode_steps=1000,
        random_return=-20.272305,
        expert_return=3234.3,
        suite="locomotion",
        published={"TD3 [TD3]": 3564.07, "reward_threshold [gym]": 3800.0},
        notes="planar one-legged hopper: root slides rootx, rootz and hinge rooty, "
        "three actuated hinges (gear 200); reward forward velocity + 1 alive - "
        "1e-3 |a|^2; terminates when unhealthy (height, angle, state bounds); "
        "1000 steps at 125 Hz. Observation: qpos without rootx, and qvel clipped "
        "to +-10 (11).",
    ),
    "walker2d": TaskDef(
        name="walker2d",
        env_id="Walker2d-v5",
        max_episode_steps=1000,
        random_return=1.629008,
        expert_return=4592.3,
        suite="locomotion",
        published={"TD3 [TD3]": 4682.82},
        notes="planar biped: root slides rootx, rootz and hinge rooty, six actuated "
        "hinges (gear 100); reward forward velocity + 1 alive - 1e-3 |a|^2; "
        "terminates when unhealthy; 1000 steps at 125 Hz. Observation: qpos "
        "without rootx, and qvel clipped to +-10 (17).",
    ),
    "halfcheetah": TaskDef(
        name="halfcheetah",
        env_id="HalfCheetah-v5",
        max_episode_steps=1000,
        random_return=-280.178953,
        expert_return=12135.0,
        suite="locomotion",
        published={"TD3 [TD3]": 9636.95, "reward_threshold [gym]": 4800.0},
        notes="planar cheetah: root slides rootx, rootz and hinge rooty, six "
        "actuated hinges; reward forward velocity - 0.1 |a|^2; never terminates; "
        "1000 steps at 20 Hz. Observation: qpos without rootx, and qvel (17).",
    ),
    "ant": TaskDef(
        name="ant",
        env_id="Ant-v5",
        max_episode_steps=1000,
        random_return=-325.6,
        expert_return=3879.7,
        hidden_joints=("root",),
        extras=(
            ExtraTopic("/odom", "nav_msgs/msg/Odometry", lambda env: _odometry(env, "root")),
            ExtraTopic("/torso/velocity", "geometry_msgs/msg/TwistStamped",
                       lambda env: _world_twist(env, "root")),
        ),
        env_kwargs={"include_cfrc_ext_in_observation": False},
        suite="locomotion",
        published={"TD3 [TD3]": 4372.44, "reward_threshold [gym]": 6000.0},
        notes="quadruped on a free joint, eight actuated hinges (gear 150); reward "
        "forward velocity + 1 healthy - 0.5 |a|^2 - contact cost; terminates when "
        "the torso leaves z in [0.2, 1]; 1000 steps at 20 Hz. Observation: "
        "qpos without x, y (torso z, quaternion w x y z, hinges), and qvel "
        "(world linear, torso-frame angular, hinges): 27. Built with "
        "include_cfrc_ext_in_observation=False: v5's default appends 78 contact "
        "forces (105 in all) that a robot does not publish; gym's Ant-v4 "
        "observation and most v4 results are the 27.",
    ),
})

SUITES = ("bundled", "locomotion")
BUNDLED: tuple[str, ...] = tuple(n for n, d in TASKS.items() if d.suite == "bundled")
LOCOMOTION: tuple[str, ...] = tuple(n for n, d in TASKS.items() if d.suite == "locomotion")


def normalized_score(definition: TaskDef, ret: float) -> float:
    """100 * (ret - random) / (expert - random) with the task's reference returns."""
    r, e = definition.random_return, definition.expert_return
    return 100.0 * (float(ret) - r) / (e - r)


def config_path(name: str) -> Path:
    """The task spec YAML of ``name``: the installed share dir first
    (``share/oil_nodes/config``), else ``src/oil_nodes/config`` of this checkout."""
    filename = f"{name}.yaml"
    try:
        from ament_index_python.packages import get_package_share_directory

        candidate = Path(get_package_share_directory(PACKAGE)) / "config" / filename
        if candidate.is_file():
            return candidate
    except Exception:  # not installed, no ament index: use the source tree
        pass
    here = Path(__file__).resolve().parent  # .../src/oil_nodes/oil_nodes/sim
    candidate = here.parent.parent / "config" / filename
    if candidate.is_file():
        return candidate
    raise FileNotFoundError(
        f"task spec for {name!r}: {filename} not in the oil_nodes share dir nor in {candidate.parent}"
    )


def camera_every(spec: TaskSpec, cam: Any) -> int:
    """Control steps between two frames of the spec camera ``cam``: its rate_hz (default: every step)."""
    if cam.rate_hz is None:
        return 1
    return max(1, int(round(spec.rate_hz / cam.rate_hz)))


def expert_config(name: str) -> Path:
    """The spec YAML the demonstrators of ``name`` act on (its own, or the privileged ``expert_spec``)."""
    from oil_nodes.sim.plugins import task_plugin

    return task_plugin(name).expert_spec_path()


def task_config(name: str) -> Path:
    """The spec YAML of task ``name`` (a built-in's in config/, a plugin's beside its module)."""
    from oil_nodes.sim.plugins import task_plugin

    return task_plugin(name).spec_path()


def make_task(name: str, spec: TaskSpec | str | Path | None = None) -> TaskBase:
    """Build the task ``name``: a plugin of the ``oil_nodes.tasks`` entry point group
    (the rows of ``TASKS`` are the built-in ones; see ``oil_nodes.sim.plugins``).
    ``spec``: the task's own spec YAML unless given."""
    from oil_nodes.sim.plugins import task_plugin

    return task_plugin(name).make(spec)


# --------------------------------------------------------------------------
# The task.


@dataclass(frozen=True)
class StepResult:
    reward: float
    terminated: bool  # the task ended it (the pendulum fell)
    truncated: bool  # max_episode_steps reached
    success: bool = False  # the task's goal is met (tasks with a success test: the arm's push)


def _message(fields: Mapping[str, Any], **top: Any) -> SimpleNamespace:
    """A message-like object from dotted field paths: {"point.x": 1.0} -> m.point.x."""
    msg = SimpleNamespace(**top)
    for path, value in fields.items():
        obj = msg
        *parents, leaf = path.split(".")
        for p in parents:
            if not hasattr(obj, p):
                setattr(obj, p, SimpleNamespace())
            obj = getattr(obj, p)
        setattr(obj, leaf, value)
    return msg


class TaskBase:
    """What every task exposes to the bridge, the demonstrators and the evaluator, given
    that a subclass sets: ``name``, ``spec``, ``model``, ``data``, ``timestep``,
    ``frame_skip``, ``dt``, ``max_episode_steps``, ``joint_names`` with ``_qpos_idx`` and
    ``_dof_idx``, ``action_low``/``action_high``, ``random_return``/``expert_return``,
    ``extra_topics`` (``ExtraTopic`` rows, read from ``_extras_source``: an object with
    ``model`` and ``data``), ``camera_views`` (``SimCamera`` rows) and ``_physics_steps``;
    and implements ``reset(seed)`` and ``step(action)``."""

    _renderer: FrameRenderer | None = None  # made on the first frame (a GL context)
    camera_views: tuple[SimCamera, ...] = ()
    # False: the spec's action limits are the actuators' ctrlrange (gymnasium's tasks). True (a robot
    # description's): a box inside it, what the policy may command (joint targets near the work pose).
    action_box_inside_ctrlrange = False

    # ---- checks ---------------------------------------------------------

    def _check_spec(self) -> None:
        """The spec against the model: rate, published topics and types, joints, action limits."""
        s, where = self.spec, f"task {self.name}: spec {self.spec.task!r}"
        if not math.isclose(s.rate_hz, 1.0 / self.dt, rel_tol=1e-9):
            raise ValueError(f"{where}: rate_hz {s.rate_hz} != 1/dt = {1.0 / self.dt} of the model")
        published = {"/joint_states": JOINT_STATE, **{e.topic: e.type for e in self.extra_topics}}
        self._check_cameras(where)
        tree = self._tf_tree(0) if s.tf_entries else None
        for src in s.observation:
            if src.is_tf:
                try:
                    tree.path(*src.frames)
                except TfError as exc:
                    raise ValueError(f"{where}: {src.topic}: {exc} (the task's /tf)") from None
                continue
            if src.topic not in published:
                raise ValueError(
                    f"{where}: observation topic {src.topic} is not published by the task "
                    f"(it publishes {', '.join(published)})"
                )
            if src.type != published[src.topic]:
                raise ValueError(f"{where}: {src.topic} has type {published[src.topic]}, spec says {src.type}")
            missing = [j for j in src.joints if j not in self.joint_names]
            if src.is_named and missing:
                raise ValueError(f"{where}: {src.topic} joints {missing} not in the model's {list(self.joint_names)}")
        a = s.action
        if sorted(a.joints) != sorted(self.actuated_joints):
            raise ValueError(
                f"{where}: action joints {list(a.joints)} != the model's actuated joints {list(self.actuated_joints)}"
            )
        for j, lo, hi in zip(a.joints, a.low, a.high):
            k = self.actuated_joints.index(j)
            lo_k, hi_k = self.ctrl_low[k], self.ctrl_high[k]
            if self.action_box_inside_ctrlrange:
                if lo < lo_k - 1e-9 or hi > hi_k + 1e-9:
                    raise ValueError(f"{where}: action limits of {j} [{lo}, {hi}] leave the actuator's ctrlrange "
                                     f"[{lo_k}, {hi_k}]")
            elif not (math.isclose(lo, lo_k) and math.isclose(hi, hi_k)):
                raise ValueError(
                    f"{where}: action limits of {j} [{lo}, {hi}] != the actuator's ctrlrange "
                    f"[{lo_k}, {hi_k}]"
                )

    # ---- the clock --------------------------------------------------------

    @property
    def sim_time(self) -> float:
        """Simulated seconds since construction; never decreases."""
        return self._physics_steps * self.timestep

    @property
    def sim_time_ns(self) -> int:
        """``sim_time`` in integer nanoseconds (for /clock and header stamps)."""
        return self._physics_steps * self._timestep_ns

    def stamp(self) -> SimpleNamespace:
        """builtin_interfaces/Time-like stamp of ``sim_time``."""
        sec, nanosec = divmod(self.sim_time_ns, 1_000_000_000)
        return SimpleNamespace(sec=int(sec), nanosec=int(nanosec))

    def command_topics(self) -> dict[str, str]:
        """topic -> message type of the command interfaces sim_bridge subscribes to: the spec's action topic."""
        return {self.spec.action.topic: self.spec.action.type}

    def command_vector(self, topic: str, msg: Any) -> np.ndarray:
        """A command message (or its bytes, from a raw subscription) as the action vector (spec
        order); MessageError if it does not fit."""
        if isinstance(msg, bytes):
            msg = deserialize(msg, self.spec.action.type, topic)
        return self.spec.action_vector(msg)

    def clip_action(self, action: Any) -> np.ndarray:
        a = checked_vector(action, self.spec.action_dim,
                           f"task {self.name}: action for joints {list(self.spec.action.joints)}")
        return np.clip(a, self.action_low, self.action_high)

    # ---- what the robot publishes ------------------------------------------

    def joint_state(self) -> tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]:
        """(names, position, velocity, effort) of the robot joints; effort is
        the actuator force on each joint (N or N m)."""
        d = self.data
        return (
            self.joint_names,
            d.qpos[self._qpos_idx].copy(),
            d.qvel[self._dof_idx].copy(),
            d.qfrc_actuator[self._dof_idx].copy(),
        )

    def extra_messages(self) -> dict[str, dict[str, float]]:
        """topic -> {field path: value} for the task's extra observation topics."""
        return {e.topic: e.read(self._extras_source) for e in self.extra_topics}

    tf_names: tuple = ()  # (parent, child) of each body the task puts on /tf: none here (robot.py's do)

    def tf_transforms(self) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
        """(parent frame, child frame, position, quaternion w x y z) of each body the
        task puts on /tf, in its parent's frame."""
        pos, quat = self.tf_poses()
        return [(parent, child, pos[i], quat[i]) for i, (parent, child) in enumerate(self.tf_names)]

    def tf_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions [n, 3] and quaternions w x y z [n, 4] of ``tf_names``' bodies."""
        return np.zeros((0, 3)), np.zeros((0, 4))

    def latest_messages(self) -> dict[str, SimpleNamespace]:
        """topic -> message-like object, with the attributes of the ROS message
        (header.stamp/frame_id, JointState name/position/..., point.x ...)."""
        stamp = self.stamp()
        names, pos, vel, eff = self.joint_state()
        out = {
            "/joint_states": SimpleNamespace(
                header=SimpleNamespace(stamp=stamp, frame_id=""),
                name=list(names),
                position=pos.tolist(),
                velocity=vel.tolist(),
                effort=eff.tolist(),
            )
        }
        for e in self.extra_topics:
            out[e.topic] = _message(
                e.read(self._extras_source), header=SimpleNamespace(stamp=stamp, frame_id=e.frame_id)
            )
        if self.spec.tf_entries:
            out.update(self._frame_messages(stamp))
        return out

    def _frame_messages(self, stamp: SimpleNamespace) -> dict[str, SimpleNamespace]:
        """The spec's frame entries (``tf:``), composed from this step's /tf as the policy
        server composes what it hears, so that in-process and over ROS see the same pose."""
        tree = self._tf_tree(stamp.sec * 1_000_000_000 + stamp.nanosec)
        return {src.topic: pose_message(tree.lookup(*src.frames)[0]) for src in self.spec.tf_entries}

    def _tf_tree(self, stamp_ns: int) -> TfTree:
        tree = TfTree(latest_only=True)
        for parent, child, pos, (w, x, y, z) in self.tf_transforms():
            tree.add(parent, child, stamp_ns, pos, (x, y, z, w))
        return tree

    def observation(self) -> np.ndarray:
        """The spec's observation vector, built like the policy server builds it."""
        return self.spec.observation_vector(self.latest_messages())

    # ---- cameras --------------------------------------------------------------

    @property
    def cameras(self) -> tuple:
        """The spec's cameras (``oil_nodes.camera.CameraSpec``), each one of the task's ``SimCamera``s."""
        return tuple(getattr(self.spec, "cameras", ()))

    def camera_every(self, cam: Any) -> int:
        return camera_every(self.spec, cam)

    def render(self, cam: Any) -> np.ndarray:
        """The frame ``cam`` (a spec camera) sees now: cam.shape, cam.dtype, RGB channel order."""
        if self._renderer is None:
            self._renderer = FrameRenderer(self.model, self.data, self.camera_views)
        return self._renderer.render(cam.name, cam.height, cam.width, cam.channels)

    def _check_cameras(self, where: str) -> None:
        known = {c.name for c in self.camera_views}
        for cam in self.cameras:
            if cam.name not in known:
                raise ValueError(f"{where}: camera {cam.name!r} is not one of the task's cameras "
                                 f"({', '.join(sorted(known)) or 'it has none'})")
            if cam.rate_hz is not None and cam.rate_hz > self.spec.rate_hz * (1 + 1e-9):
                raise ValueError(f"{where}: camera {cam.name} rate_hz {cam.rate_hz:g} is above the control rate "
                                 f"{self.spec.rate_hz:g} (a frame is rendered at most once per control step)")

    # ---- scores -------------------------------------------------------------

    def normalized_score(self, ret: float) -> float:
        """100 * (ret - random) / (expert - random): 0 random, 100 the expert."""
        r, e = self.random_return, self.expert_return
        return 100.0 * (float(ret) - r) / (e - r)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class SimTask(TaskBase):
    """One gymnasium MuJoCo task; see the module docstring."""

    def __init__(self, definition: TaskDef, spec: TaskSpec | str | Path | None = None):
        import gymnasium  # noqa: F401  (registers the MuJoCo envs)
        import mujoco

        self.definition = definition
        self.name = definition.name
        self.max_episode_steps = definition.max_episode_steps
        self.env = gymnasium.make(definition.env_id, **dict(definition.env_kwargs)).unwrapped
        self.model = self.env.model
        self.data = self.env.data
        self.frame_skip = int(self.env.frame_skip)
        self.timestep = float(self.model.opt.timestep)
        self.dt = self.timestep * self.frame_skip
        self._timestep_ns = int(round(self.timestep * 1e9))

        m = self.model
        jname = lambda j: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)  # noqa: E731
        hidden = set(definition.hidden_joints)
        unknown = hidden - {jname(j) for j in range(m.njnt)}
        if unknown:
            raise ValueError(f"task {self.name}: hidden joints {sorted(unknown)} not in the model")
        joints = [j for j in range(m.njnt) if jname(j) not in hidden]
        for j in joints:
            if int(m.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                raise ValueError(f"task {self.name}: joint {jname(j)} is not a hinge or slide")
        self.joint_names: tuple[str, ...] = tuple(jname(j) for j in joints)
        self._qpos_idx = np.array([m.jnt_qposadr[j] for j in joints], dtype=int)
        self._dof_idx = np.array([m.jnt_dofadr[j] for j in joints], dtype=int)

        # Actuators: one per actuated joint, in model order.
        self.actuated_joints: tuple[str, ...] = tuple(
            jname(int(m.actuator_trnid[a, 0])) for a in range(m.nu)
        )
        self.ctrl_low = m.actuator_ctrlrange[:, 0].copy()
        self.ctrl_high = m.actuator_ctrlrange[:, 1].copy()

        self.extra_topics: tuple[ExtraTopic, ...] = definition.extras
        self._extras_source = self.env  # what the ExtraTopic readers get (model, data)
        self.camera_views = definition.cameras
        for geom, (radius, rgba) in definition.camera_markers.items():
            g = m.geom(geom).id
            if m.geom_contype[g] or m.geom_conaffinity[g]:
                raise ValueError(f"task {self.name}: camera marker {geom!r} collides; only a visual geom may change size")
            m.geom_size[g, 0], m.geom_rbound[g], m.geom_rgba[g] = radius, radius, rgba
        self.spec = spec if isinstance(spec, TaskSpec) else TaskSpec.load(spec or config_path(self.name))
        self._check_spec()
        # The spec's action order -> the model's actuator order.
        order = list(self.spec.action.joints)
        self._ctrl_from_action = np.array([order.index(j) for j in self.actuated_joints], dtype=int)
        self.action_low = np.array([self.ctrl_low[self.actuated_joints.index(j)] for j in order])
        self.action_high = np.array([self.ctrl_high[self.actuated_joints.index(j)] for j in order])

        self._physics_steps = 0  # since construction: the clock
        self.steps = 0  # control steps in this episode
        self.episode_return = 0.0
        self.seed: int | None = None
        self.done = True  # no episode until reset()
        self.last_action = np.zeros(self.spec.action_dim)

    # ---- episodes ---------------------------------------------------------

    def reset(self, seed: int) -> None:
        """Start an episode; the same seed gives the same episode, bit for bit."""
        seed = int(seed)
        self.env.reset(seed=seed)  # mj_resetData + the env's seeded initial state
        self.seed = seed
        self.steps = 0
        self.episode_return = 0.0
        self.done = False
        self.last_action = np.zeros(self.spec.action_dim)

    def step(self, action: Any) -> StepResult:
        """One control step (``frame_skip`` physics steps) with ``action``
        (spec order), clipped to the actuator limits."""
        if self.done:
            raise RuntimeError(f"task {self.name}: no episode running; call reset(seed) first")
        a = self.clip_action(action)
        ctrl = a[self._ctrl_from_action]
        _, reward, terminated, _, _ = self.env.step(ctrl)
        self._physics_steps += self.frame_skip
        self.steps += 1
        self.last_action = a
        reward = float(reward)
        self.episode_return += reward
        terminated = bool(terminated)
        truncated = not terminated and self.steps >= self.max_episode_steps
        self.done = terminated or truncated
        return StepResult(reward, terminated, truncated)

    # ---- scores -------------------------------------------------------------

    @property
    def random_return(self) -> float:
        return self.definition.random_return

    @property
    def expert_return(self) -> float:
        return self.definition.expert_return

    def close(self) -> None:
        super().close()
        self.env.close()

    @property
    def origin(self) -> str:
        """Where the model comes from, for logs."""
        return self.definition.env_id

    def __repr__(self) -> str:
        return f"SimTask({self.name!r}, {self.definition.env_id}, dt={self.dt}, joints={list(self.joint_names)})"


# --------------------------------------------------------------------------
# The built-in tasks as plugins (registered in setup.py, group oil_nodes.tasks):
# each is its row of TASKS.


class GymnasiumTask(TaskPlugin):
    """A built-in task: one row of ``tasks.TASKS`` (its ``name``)."""

    @classmethod
    def make(cls, spec: TaskSpec | str | Path | None = None) -> Any:
        return SimTask(TASKS[cls.name], spec)

    @classmethod
    def spec_path(cls) -> Path:
        return config_path(cls.name)

    @classmethod
    def expert_spec_path(cls) -> Path:
        return config_path(TASKS[cls.name].expert_spec or cls.name)

    @classmethod
    def reference_returns(cls) -> tuple[float, float]:
        return TASKS[cls.name].random_return, TASKS[cls.name].expert_return


class Reacher(GymnasiumTask):
    name = "reacher"


class ReacherCamera(GymnasiumTask):
    name = "reacher_camera"


class InvertedDoublePendulum(GymnasiumTask):
    name = "inverted_double_pendulum"


class Hopper(GymnasiumTask):
    name = "hopper"


class Walker2d(GymnasiumTask):
    name = "walker2d"


class HalfCheetah(GymnasiumTask):
    name = "halfcheetah"


class Ant(GymnasiumTask):
    name = "ant"
