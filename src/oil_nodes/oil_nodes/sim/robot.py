"""Any MJCF robot behind sim_bridge: the robot description YAML and the simulation it drives.

A robot description (a YAML file beside the task spec) says what the MJCF does
not: which joints are the robot's, which actuators a command drives and how,
which bodies go out on /tf, the cameras, and the rates. ``docs/your-robot.md``
documents every key; in short:

    robot: panda
    mjcf: panda.xml               # relative to this file; or {package: gymnasium_robotics, file: envs/...}
    joints: [joint1, ...]         # published on /joint_states, in the model's order
    command:
      mode: position              # position | velocity | torque: what the actuators' ctrl means
      actuators: [act1, ...]      # the command's order (a Float64MultiArray's data)
      hold: {finger: 0.0}         # actuators no command drives, held at this ctrl
      forward_topic: /panda/forward_command_controller/commands          # std_msgs/Float64MultiArray
      trajectory_topic: /panda/joint_trajectory_controller/joint_trajectory  # trajectory_msgs/JointTrajectory
    tf: {frame: world, bodies: [link0, ...]}
    cameras: [{name: front, lookat: [0.5, 0, 0], distance: 1.2, azimuth: 180, elevation: -30}]
    control_rate_hz: 50
    physics_steps: 4              # the model's timestep becomes 1 / (control_rate_hz * physics_steps)
    gravity_compensation: true    # the robot's links weightless to the joints (gravcomp), as the
                                  # arm's own controller compensates gravity (Franka's does); default false

MJCF files may name files inside installed Python packages as
``package://<package>/<path>`` (URDF's convention): the loader replaces those
with the package's directory before MuJoCo parses the text, so a model
includes a package's meshes and chains in place (gymnasium-robotics' Panda)
without copying them.

The mode is checked against the MJCF, not converted: a ``position`` actuator
is a servo (gain kp, bias -kp q), ``velocity`` one with bias -kv qdot only,
``torque`` a motor (no bias). A command goes to ``data.ctrl`` as it is,
clipped to the actuators' ctrlrange, as ros2_control's forward controllers
hand it to the hardware interface.

This module does not import rclpy.
"""

from __future__ import annotations

import inspect
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any, ClassVar

import numpy as np

from oil_nodes.sim.plugins import TaskPlugin
from oil_nodes.sim.render import SimCamera
from oil_nodes.sim.tasks import StepResult, TaskBase
from oil_nodes.spec import JOINT_TRAJECTORY, TaskSpec, load_yaml
from oil_nodes.tf import CONJ_HAMILTON

MODES = ("position", "velocity", "torque")
FORWARD_TYPE = "std_msgs/msg/Float64MultiArray"
TOP_KEYS = {"robot", "description", "mjcf", "joints", "command", "tf", "cameras", "control_rate_hz",
            "physics_steps", "gravity_compensation"}
PACKAGE_URI = re.compile(r"package://([A-Za-z0-9_.\-]+)/")


class RobotDescriptionError(ValueError):
    """A robot description is malformed or does not fit its MJCF; names the file and key."""


class CommandError(ValueError):
    """A command does not fit the robot (a joint it lacks, a wrong length); nothing of it is applied."""


# Which JointTrajectoryPoint field a command mode reads.
POINT_FIELD = {"position": "positions", "velocity": "velocities", "torque": "effort"}


@dataclass(frozen=True)
class RobotDescription:
    name: str
    source: Path  # the YAML
    mjcf: Path
    joints: tuple[str, ...]
    mode: str
    actuators: tuple[str, ...]
    hold: Mapping[str, float]
    forward_topic: str
    trajectory_topic: str
    tf_frame: str
    tf_bodies: tuple[str, ...]
    cameras: tuple[SimCamera, ...]
    control_rate_hz: float
    physics_steps: int
    gravity_compensation: bool = False

    @property
    def timestep(self) -> float:
        return 1.0 / (self.control_rate_hz * self.physics_steps)

    def command_topics(self) -> dict[str, str]:
        """topic -> message type of the command interfaces."""
        out = {}
        if self.forward_topic:
            out[self.forward_topic] = FORWARD_TYPE
        if self.trajectory_topic:
            out[self.trajectory_topic] = JOINT_TRAJECTORY
        return out

    def mjspec(self) -> Any:
        """The MJCF as a ``mujoco.MjSpec`` (``package://`` resolved), ready for a task's ``scene``."""
        import mujoco

        return mujoco.MjSpec.from_string(resolve_package_uris(self.mjcf.read_text(), self.mjcf))


def package_dir(package: str, where: str) -> Path:
    """The directory of an installed Python package."""
    import importlib.util

    found = importlib.util.find_spec(package)
    if found is None or not found.submodule_search_locations:
        raise RobotDescriptionError(f"{where}: package {package!r} is not installed (no such Python package)")
    return Path(next(iter(found.submodule_search_locations))).resolve()


def resolve_package_uris(text: str, source: Path) -> str:
    """``package://pkg/`` -> the package's directory; relative ``file=`` paths of the
    model stay relative to ``source``'s directory (MuJoCo parses a string, not the file)."""
    text = PACKAGE_URI.sub(lambda m: str(package_dir(m.group(1), f"MJCF {source}")) + "/", text)
    base = source.resolve().parent

    def absolute(match: re.Match) -> str:
        attr, value = match.group(1), match.group(2)
        return f'{attr}="{value if Path(value).is_absolute() else base / value}"'

    # include files and directories of the model; asset files take meshdir/texturedir
    # (which this makes absolute), so they are left alone.
    return re.sub(r'\b(file|meshdir|texturedir|assetdir)="([^"]*)"',
                  lambda m: absolute(m) if m.group(1) != "file" or _is_include(text, m.start()) else m.group(0),
                  text)


def _is_include(text: str, at: int) -> bool:
    tag_start = text.rfind("<", 0, at)
    return text.startswith("<include", tag_start)


class _Parser:
    def __init__(self, source: Path):
        self.source = source

    def fail(self, key: str, why: str) -> RobotDescriptionError:
        return RobotDescriptionError(f"robot description {self.source}: {key}: {why}")

    def mapping(self, value: Any, key: str, allowed: set[str], required: tuple[str, ...]) -> dict:
        if not isinstance(value, dict):
            raise self.fail(key or "(top)", f"expected a mapping, got {type(value).__name__}")
        unknown = sorted(set(value) - allowed)
        if unknown:
            raise self.fail(f"{key}.{unknown[0]}" if key else unknown[0],
                            f"unknown key (allowed: {', '.join(sorted(allowed))})")
        for req in required:
            if req not in value:
                raise self.fail(f"{key}.{req}" if key else req, "missing required key")
        return value

    def names(self, value: Any, key: str, allow_empty: bool = False) -> tuple[str, ...]:
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value) or (
                not value and not allow_empty):
            raise self.fail(key, f"expected a list of names, got {value!r}")
        dup = sorted({v for v in value if value.count(v) > 1})
        if dup:
            raise self.fail(key, f"{dup[0]!r} is named twice")
        return tuple(value)

    def number(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(key, f"expected a finite number, got {value!r}")
        return float(value)

    def topic(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or not value.startswith("/"):
            raise self.fail(key, f"expected a topic name starting with /, got {value!r}")
        return value

    def mjcf(self, value: Any) -> Path:
        if isinstance(value, str):
            path = Path(value) if Path(value).is_absolute() else self.source.resolve().parent / value
        elif isinstance(value, dict):
            v = self.mapping(value, "mjcf", {"package", "file"}, ("package", "file"))
            path = package_dir(str(v["package"]), f"robot description {self.source}: mjcf.package") / str(v["file"])
        else:
            raise self.fail("mjcf", f"expected a path or {{package, file}}, got {value!r}")
        if not path.is_file():
            raise self.fail("mjcf", f"no such file {path}")
        return path

    def parse(self, data: Any) -> RobotDescription:
        d = self.mapping(data, "", TOP_KEYS, ("robot", "mjcf", "joints", "command", "control_rate_hz",
                                               "physics_steps"))
        c = self.mapping(d["command"], "command", {"mode", "actuators", "hold", "forward_topic", "trajectory_topic"},
                         ("mode", "actuators"))
        if c["mode"] not in MODES:
            raise self.fail("command.mode", f"{c['mode']!r} is not one of {', '.join(MODES)}")
        hold = c.get("hold") or {}
        if not isinstance(hold, dict):
            raise self.fail("command.hold", f"expected {{actuator: ctrl}}, got {hold!r}")
        hold = {str(k): self.number(v, f"command.hold.{k}") for k, v in hold.items()}
        forward = self.topic(c["forward_topic"], "command.forward_topic") if c.get("forward_topic") else ""
        trajectory = self.topic(c["trajectory_topic"], "command.trajectory_topic") if c.get("trajectory_topic") else ""
        if not forward and not trajectory:
            raise self.fail("command", "names neither forward_topic nor trajectory_topic")
        tf = self.mapping(d.get("tf") or {"bodies": []}, "tf", {"frame", "bodies"}, ("bodies",))
        cameras = []
        for i, cam in enumerate(d.get("cameras") or []):
            key = f"cameras[{i}]"
            cam = self.mapping(cam, key, {"name", "lookat", "distance", "azimuth", "elevation"},
                               ("name", "lookat", "distance"))
            lookat = cam["lookat"]
            if not isinstance(lookat, list) or len(lookat) != 3:
                raise self.fail(f"{key}.lookat", f"expected [x, y, z], got {lookat!r}")
            cameras.append(SimCamera(str(cam["name"]), tuple(self.number(v, f"{key}.lookat") for v in lookat),
                                     self.number(cam["distance"], f"{key}.distance"),
                                     self.number(cam.get("azimuth", 90.0), f"{key}.azimuth"),
                                     self.number(cam.get("elevation", -90.0), f"{key}.elevation")))
        rate = self.number(d["control_rate_hz"], "control_rate_hz")
        steps = d["physics_steps"]
        if rate <= 0:
            raise self.fail("control_rate_hz", f"must be > 0, got {rate}")
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise self.fail("physics_steps", f"expected an integer >= 1, got {steps!r}")
        gravcomp = d.get("gravity_compensation", False)
        if not isinstance(gravcomp, bool):
            raise self.fail("gravity_compensation", f"expected true or false, got {gravcomp!r}")
        return RobotDescription(
            name=str(d["robot"]), source=self.source, mjcf=self.mjcf(d["mjcf"]),
            joints=self.names(d["joints"], "joints"), mode=c["mode"],
            actuators=self.names(c["actuators"], "command.actuators"), hold=hold,
            forward_topic=forward, trajectory_topic=trajectory, tf_frame=str(tf.get("frame", "world")),
            tf_bodies=self.names(tf["bodies"], "tf.bodies", allow_empty=True), cameras=tuple(cameras),
            control_rate_hz=rate, physics_steps=steps, gravity_compensation=gravcomp)


def load_robot(path: str | Path) -> RobotDescription:
    """Read and check a robot description YAML (the MJCF is checked when it compiles: ``RobotSim``)."""
    path = Path(path)
    try:
        data = load_yaml(path.read_text())
    except OSError as exc:
        raise RobotDescriptionError(f"robot description {path}: cannot read: {exc}") from exc
    except Exception as exc:  # a YAML syntax error
        raise RobotDescriptionError(f"robot description {path}: not YAML: {exc}") from exc
    return _Parser(path).parse(data)


def _actuator_mode(m: Any, a: int) -> str:
    """What actuator ``a``'s ctrl means, read from its gain and bias."""
    import mujoco

    gain, bias = m.actuator_gainprm[a], m.actuator_biasprm[a]
    if int(m.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE):
        return "torque"
    if int(m.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_AFFINE):
        if math.isclose(bias[1], -gain[0]) and gain[0] > 0:
            return "position"
        if bias[1] == 0 and math.isclose(bias[2], -gain[0]) and gain[0] > 0:
            return "velocity"
    return "other"


class RobotSim(TaskBase):
    """A robot description's MJCF plus a task plugin (``RobotTask``, below): the
    same interface as ``tasks.SimTask``, so the bridge, demonstrators and the
    evaluator drive either. The spec's action limits may be a box inside the
    actuators' ctrlrange (a work-space box for joint targets); commands are clipped to it."""

    action_box_inside_ctrlrange = True

    def __init__(self, plugin: Any, robot: RobotDescription, spec: TaskSpec | str | Path):
        import mujoco

        self.plugin, self.robot = plugin, robot
        self.name = plugin.name
        self.max_episode_steps = int(plugin.max_episode_steps)
        where = f"robot description {robot.source}"
        mjspec = robot.mjspec()
        plugin.scene(mjspec)
        mjspec.option.timestep = robot.timestep
        self.model = self._compile(mjspec, where)
        if robot.gravity_compensation:
            # The bodies that the robot's joints move (each joint's body and all below it).
            m = self.model
            moved = {m.jnt_bodyid[m.joint(j).id] for j in robot.joints if j in [m.joint(i).name for i in range(m.njnt)]}
            for b in range(1, m.nbody):
                up = b
                while up and up not in moved:
                    up = int(m.body_parentid[up])
                if up and m.body(b).name:
                    mjspec.body(m.body(b).name).gravcomp = 1.0
            self.model = self._compile(mjspec, where)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.frame_skip = robot.physics_steps
        self.timestep = float(m.opt.timestep)
        self.dt = self.timestep * self.frame_skip
        self._timestep_ns = int(round(self.timestep * 1e9))

        model_joints = [m.joint(j).name for j in range(m.njnt)]
        missing = [j for j in robot.joints if j not in model_joints]
        if missing:
            raise RobotDescriptionError(f"{where}: joints: {missing} not in the MJCF's joints {model_joints}")
        joints = sorted(model_joints.index(j) for j in robot.joints)  # the model's order
        for j in joints:
            if int(m.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                raise RobotDescriptionError(f"{where}: joints: {model_joints[j]} is not a hinge or slide")
        self.joint_names: tuple[str, ...] = tuple(model_joints[j] for j in joints)
        self._qpos_idx = np.array([m.jnt_qposadr[j] for j in joints], dtype=int)
        self._dof_idx = np.array([m.jnt_dofadr[j] for j in joints], dtype=int)

        model_actuators = [m.actuator(a).name for a in range(m.nu)]
        for key, names in (("command.actuators", robot.actuators), ("command.hold", tuple(robot.hold))):
            unknown = [a for a in names if a not in model_actuators]
            if unknown:
                raise RobotDescriptionError(f"{where}: {key}: {unknown} not in the MJCF's actuators {model_actuators}")
        self._ctrl_idx = np.array([model_actuators.index(a) for a in robot.actuators], dtype=int)
        self._hold_idx = np.array([model_actuators.index(a) for a in robot.hold], dtype=int)
        self._hold_ctrl = np.array(list(robot.hold.values()), dtype=np.float64)
        self.actuated_joints: tuple[str, ...] = ()
        for a, k in zip(robot.actuators, self._ctrl_idx):
            if int(m.actuator_trntype[k]) != int(mujoco.mjtTrn.mjTRN_JOINT):
                raise RobotDescriptionError(f"{where}: command.actuators: {a} does not drive a joint")
            joint = model_joints[int(m.actuator_trnid[k, 0])]
            if joint not in self.joint_names:
                raise RobotDescriptionError(f"{where}: command.actuators: {a} drives {joint}, not one of joints")
            mode = _actuator_mode(m, k)
            if mode != robot.mode:
                raise RobotDescriptionError(f"{where}: command.mode is {robot.mode}, but actuator {a} is a "
                                            f"{mode} actuator in the MJCF (its gain and bias)")
            self.actuated_joints += (joint,)
        self.ctrl_low = m.actuator_ctrlrange[self._ctrl_idx, 0].copy()
        self.ctrl_high = m.actuator_ctrlrange[self._ctrl_idx, 1].copy()

        body_names = [m.body(b).name for b in range(m.nbody)]
        unknown = [b for b in robot.tf_bodies if b not in body_names]
        if unknown:
            raise RobotDescriptionError(f"{where}: tf.bodies: {unknown} not in the MJCF's bodies")
        unknown = [b for b in plugin.tf_objects if b not in body_names]
        if unknown:
            raise RobotDescriptionError(f"task {plugin.name}: tf_objects: {unknown} not among the scene's bodies")
        tf_bodies = (*robot.tf_bodies, *plugin.tf_objects)
        self._tf_ids = np.array([body_names.index(b) for b in tf_bodies], dtype=int)
        # Each body's parent on /tf: its nearest ancestor among the named bodies, else the frame (a tree, as tf2 wants).
        named = {int(b) for b in self._tf_ids}
        self._tf_parents = []
        for b in self._tf_ids:
            p = int(m.body_parentid[b])
            while p != 0 and p not in named:
                p = int(m.body_parentid[p])
            self._tf_parents.append(p if p in named else -1)
        self._tf_parents = np.array(self._tf_parents, dtype=int)
        # Names fixed once (a body's name lookup per control step cost more than its pose).
        self._tf_names = [(body_names[p] if p >= 0 else robot.tf_frame, body_names[b])
                          for b, p in zip(self._tf_ids, self._tf_parents)]
        # Those posed in a named parent's frame, not the fixed one: their rows, bodies and parents.
        self._tf_child = np.flatnonzero(self._tf_parents >= 0)
        self._tf_child_bodies, self._tf_child_parents = self._tf_ids[self._tf_child], self._tf_parents[self._tf_child]

        self.extra_topics = tuple(plugin.extras)
        self._extras_source = self
        self.camera_views = robot.cameras
        self.spec = spec if isinstance(spec, TaskSpec) else TaskSpec.load(spec)
        self._check_spec()
        topics = robot.command_topics()
        a = self.spec.action
        if topics.get(a.topic) != a.type:
            raise ValueError(f"task {self.name}: spec {self.spec.task!r}: action topic {a.topic} ({a.type}) is not "
                             f"one of the robot's command interfaces "
                             f"({', '.join(f'{t} {ty}' for t, ty in topics.items())})")
        order = list(self.spec.action.joints)
        self._ctrl_from_action = np.array([order.index(j) for j in self.actuated_joints], dtype=int)
        self._forward_order = np.array([self.actuated_joints.index(j) for j in order], dtype=int)
        self._checked_names: tuple[str, ...] | None = None  # a trajectory's joint names, checked; their order
        self._names_order = np.empty(0, dtype=int)
        self._command_readers: dict[str, Any] = {}  # topic -> cdr.LayoutReader
        # The spec's box (inside the ctrlrange, checked above): commands are clipped to it.
        self.action_low = np.array(self.spec.action.low, dtype=np.float64)
        self.action_high = np.array(self.spec.action.high, dtype=np.float64)

        self.random_return = float(plugin.random_return)
        self.expert_return = float(plugin.expert_return)
        self._physics_steps = 0
        self.steps = 0
        self.episode_return = 0.0
        self.seed: int | None = None
        self.done = True
        self.succeeded = False
        self.last_action = np.zeros(self.spec.action_dim)

    def _compile(self, mjspec: Any, where: str) -> Any:
        try:
            return mjspec.compile()
        except Exception as exc:  # mujoco's compile error says which element
            raise RobotDescriptionError(f"{where}: MJCF {self.robot.mjcf} does not compile: {exc}") from exc

    # ---- helpers for plugins ----------------------------------------------------

    def body_xpos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def site_xpos(self, name: str) -> np.ndarray:
        return self.data.site(name).xpos.copy()

    # ---- commands -----------------------------------------------------------------

    def command_topics(self) -> dict[str, str]:
        """topic -> type of the command interfaces (the robot description's)."""
        return self.robot.command_topics()

    def command_vector(self, topic: str, msg: Any) -> np.ndarray:
        """A command message as the action vector (spec order), or ``CommandError``.

        Forward (Float64MultiArray): one value per ``command.actuators``, in that order.
        JointTrajectory: by joint name, from the first point (what a trajectory
        controller reaches first; the policy server sends one point a control period
        ahead), its positions, velocities or effort by the command mode. Every
        commanded joint must be named, and no other: a joint the model lacks is
        refused by name, and nothing of the message is applied. ``msg`` may be the
        message's bytes (a raw subscription's)."""
        joints = self.actuated_joints
        if topic not in (self.robot.trajectory_topic, self.robot.forward_topic):
            raise CommandError(f"{topic} is not one of the robot's command topics")
        if isinstance(msg, bytes):
            msg = self._read_command(topic, msg)
        if topic == self.robot.trajectory_topic:
            names = tuple(msg.joint_names)
            if names != self._checked_names:  # checked once for each order of names, then only looked up
                self._check_trajectory_names(topic, names)
            if not len(msg.points):
                raise CommandError(f"{topic}: a trajectory with no points; refused")
            field = POINT_FIELD[self.robot.mode]
            values = np.asarray(getattr(msg.points[0], field), dtype=np.float64)
            if values.shape != (len(names),):
                raise CommandError(f"{topic}: points[0].{field} has {values.size} values for "
                                   f"{len(names)} joint names; trajectory refused")
            action = values[self._names_order]
        else:
            values = np.asarray(msg.data, dtype=np.float64)
            if values.shape != (len(joints),):
                raise CommandError(f"{topic}: {values.size} values, the robot's command has {len(joints)} "
                                   f"({', '.join(self.robot.actuators)}); refused")
            action = values[self._forward_order]
        if not np.all(np.isfinite(action)):
            raise CommandError(f"{topic}: non-finite command {action.tolist()}; refused")
        return action

    def _check_trajectory_names(self, topic: str, names: tuple[str, ...]) -> None:
        joints = self.actuated_joints
        unknown = [n for n in names if n not in joints]
        if unknown:
            raise CommandError(f"{topic}: joint(s) {unknown} are not joints this robot commands "
                               f"({', '.join(joints)}); trajectory refused")
        missing = [j for j in joints if j not in names]
        if missing or len(set(names)) != len(names):
            raise CommandError(f"{topic}: joint_names {list(names)} must name each of {list(joints)} once "
                               f"(missing {missing}); trajectory refused")
        self._checked_names, self._names_order = names, np.array([names.index(j) for j in self.spec.action.joints])

    def _read_command(self, topic: str, raw: bytes) -> Any:
        """A serialized command as an object with its message's fields. A one-point trajectory
        (what policies send) and a forward command are read by offsets (cdr.LayoutReader: in
        lock-step every command waits on this, and rclpy's objects took 70 µs a JointTrajectory);
        a longer trajectory is deserialized in full."""
        from oil_nodes.cdr import LayoutReader
        from oil_nodes.msgtypes import typestore

        field = POINT_FIELD[self.robot.mode]
        trajectory = topic == self.robot.trajectory_topic
        reader = self._command_readers.get(topic)
        if reader is None:
            fields = ["joint_names", f"points.{field}", "points.time_from_start.sec"] if trajectory else ["data"]
            reader = self._command_readers[topic] = LayoutReader(typestore(), self.command_topics()[topic], fields)
        try:
            columns = reader.read(raw)
        except (ValueError, UnicodeDecodeError) as exc:  # CdrDecodeError is a ValueError
            raise CommandError(f"{topic}: not a {self.command_topics()[topic]} ({exc}); refused") from None
        if not trajectory:
            return SimpleNamespace(data=columns["data"])
        if len(columns["points.time_from_start.sec"]) != 1:
            return typestore().deserialize_cdr(raw, JOINT_TRAJECTORY)
        return SimpleNamespace(joint_names=columns["joint_names"],
                               points=[SimpleNamespace(**{field: columns[f"points.{field}"]})])

    # ---- episodes ---------------------------------------------------------------

    def reset(self, seed: int) -> None:
        """``mj_resetData``, the held actuators' ctrl, then the plugin's seeded reset."""
        import mujoco

        seed = int(seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.ctrl[self._hold_idx] = self._hold_ctrl
        self.plugin.reset(self, np.random.default_rng(seed))
        mujoco.mj_forward(self.model, self.data)
        self.seed, self.steps, self.episode_return = seed, 0, 0.0
        self.done, self.succeeded = False, False
        self.last_action = np.zeros(self.spec.action_dim)

    def step(self, action: Any) -> StepResult:
        """One control step (``physics_steps`` physics steps) with ``action`` (spec order), clipped."""
        import mujoco

        if self.done:
            raise RuntimeError(f"task {self.name}: no episode running; call reset(seed) first")
        a = self.clip_action(action)
        self.data.ctrl[self._ctrl_idx] = a[self._ctrl_from_action]
        for _ in range(self.frame_skip):
            mujoco.mj_step(self.model, self.data)
        # mj_step leaves body poses at the start of its last step: bring them to the new
        # qpos, so /tf, the extra topics and the reward see the state JointState reports.
        mujoco.mj_kinematics(self.model, self.data)
        self._physics_steps += self.frame_skip
        self.steps += 1
        self.last_action = a
        reward = float(self.plugin.reward(self, a))
        self.episode_return += reward
        success = bool(self.plugin.success(self))
        self.succeeded = self.succeeded or success
        terminated = bool(self.plugin.terminated(self))
        truncated = not terminated and self.steps >= self.max_episode_steps
        self.done = terminated or truncated
        return StepResult(reward, terminated, truncated, success)

    # ---- /tf ---------------------------------------------------------------------

    @property
    def tf_names(self) -> list[tuple[str, str]]:
        """(parent, child) frame names of each tf body, in /tf's order."""
        return self._tf_names

    def tf_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions [n, 3] and quaternions w x y z [n, 4] of the tf bodies, each in its parent's frame."""
        d = self.data
        pos, quat = d.xpos[self._tf_ids], d.xquat[self._tf_ids]  # copies (fancy indexing)
        if len(self._tf_child):
            # In the parent's frame, all at once: p_rel = R_p^T (p - p_p), q_rel = conj(q_p) * q
            # (one einsum each: this runs every control step, and numpy's per-call cost dominates).
            b, p = self._tf_child_bodies, self._tf_child_parents
            pos[self._tf_child] = np.einsum("nji,nj->ni", d.xmat[p].reshape(-1, 3, 3), d.xpos[b] - d.xpos[p])
            quat[self._tf_child] = np.einsum("ijk,nj,nk->ni", CONJ_HAMILTON, d.xquat[p], d.xquat[b])
        return pos, quat

    @property
    def origin(self) -> str:
        """Where the model comes from, for logs."""
        return f"robot {self.robot.name}: {self.robot.mjcf}"

    def __repr__(self) -> str:
        return (f"RobotSim({self.name!r}, robot {self.robot.name} from {self.robot.mjcf.name}, dt={self.dt}, "
                f"joints={list(self.joint_names)})")


@dataclass(frozen=True)
class CorpusPlan:
    """A task's corpora at scale 1 (see ``sim/corpora.py``): the mixed corpus's
    labelled and unlabelled expert episodes and {worse level: count}, and the
    number of learning-history episodes."""

    labelled: int
    unlabelled: int
    worse: Mapping[str, int]
    history: int


class RobotTask(TaskPlugin):
    """A task on a robot description. Subclass it and set the class attributes;
    override ``reset``, ``reward``, ``success`` (and ``terminated``, ``scene``).

    Each hook gets the running ``RobotSim`` (``sim.model``, ``sim.data``, and
    helpers such as ``sim.body_xpos(name)``); ``reset`` also gets a generator
    seeded from the episode's seed, so one seed is one episode, bit for bit.
    ``random_return`` and ``expert_return`` are the 0 and 100 of the normalized
    score (measure them with the task's random and expert demonstrators).
    """

    robot: ClassVar[str] = ""  # robot description YAML, relative to the class's module
    spec: ClassVar[str] = ""  # task spec YAML, relative to the class's module
    max_episode_steps: ClassVar[int] = 100
    random_return: ClassVar[float] = -1.0
    expert_return: ClassVar[float] = 0.0
    extras: ClassVar[tuple] = ()  # tasks.ExtraTopic rows: the task's observation topics besides /joint_states
    # Bodies of the task's scene put on /tf after the robot's (in the world frame unless a robot
    # body is an ancestor), as a perception system names the objects it tracks. In lock-step, a
    # frame on /tf costs less than a topic of its own: one message fewer to send and to wait for.
    tf_objects: ClassVar[tuple[str, ...]] = ()
    # Demonstrators (optional): a law class (sim, Flaws) -> see demonstrators.py, the
    # levels' flaws, the skill path, the corpus plan.
    expert_law: ClassVar[Any] = None
    levels: ClassVar[Mapping[str, Any]] = {}
    skill_path: ClassVar[tuple] = ()
    corpora: ClassVar[CorpusPlan | None] = None

    def scene(self, spec: Any) -> None:
        """Add the task's objects to the robot's model (a ``mujoco.MjSpec``) before it compiles."""

    def reset(self, sim: Any, rng: np.random.Generator) -> None:
        """Set the episode's initial state in ``sim.data`` (after ``mj_resetData``)."""

    def reward(self, sim: Any, action: np.ndarray) -> float:
        raise NotImplementedError(f"task {self.name}: reward() not written")

    def success(self, sim: Any) -> bool:
        return False

    def terminated(self, sim: Any) -> bool:
        """The episode ends here (default: on success)."""
        return self.success(sim)

    @classmethod
    def resolve(cls, relative: str) -> Path:
        """A file named by the class, relative to the module that defines it."""
        path = Path(relative)
        if not path.is_absolute():
            path = Path(inspect.getfile(cls)).resolve().parent / path
        if not path.is_file():
            raise FileNotFoundError(f"task {cls.name}: {relative!r} not found (looked at {path})")
        return path

    @classmethod
    def reference_returns(cls) -> tuple[float, float]:
        return float(cls.random_return), float(cls.expert_return)

    @classmethod
    def spec_path(cls) -> Path:
        if not cls.spec:
            raise ValueError(f"task {cls.name}: the plugin class {cls.__qualname__} names no spec")
        return cls.resolve(cls.spec)

    @classmethod
    def make(cls, spec: TaskSpec | str | Path | None = None) -> Any:
        if not cls.robot:
            raise ValueError(f"task {cls.name}: the plugin class {cls.__qualname__} names no robot description")
        return RobotSim(cls(), load_robot(cls.resolve(cls.robot)), spec or cls.spec_path())
