"""The Franka Panda pushes a block to a goal on a table: a manipulation task on a real arm model.

The robot is ``config/robots/panda.yaml`` (gymnasium-robotics' Panda MJCF, used
in place). The task (``PandaPush``, a ``RobotTask`` plugin) adds what the model
does not say:

* scene: a 5 cm block (free joint, 0.1 kg) on the table, a goal marker (a mocap
  body, no collision), a fingertip site between the fingers; the arm's links
  below the wrist do not collide (only the hand and fingers touch the block and
  table: contact where it matters, and the physics step stays cheap).
* reset (from the seed): the arm at its home pose plus up to 0.05 rad per joint,
  the block at x in [0.45, 0.55] m, y in [-0.10, 0.10] m, the goal 0.10-0.15 m
  from it in a direction within 60 degrees of straight ahead (+x).
* reward: -(block to goal distance), per control step (m).
* success: the block's centre within 3 cm of the goal; the episode then ends
  (terminated). 100 control steps at 25 Hz (4 s) otherwise (truncated).

Observation (``config/panda_push.yaml``): the seven arm joints' positions and
velocities (/joint_states), the block's and the goal's x, y and the wrist's
position (frames ``block``, ``goal`` and ``panda0_link7`` on /tf, as a tracker
and the arm's state publisher would give them). Action: the seven joints' position targets
(trajectory_msgs/JointTrajectory, one point, as a joint trajectory controller
takes it).

The expert (``PushLaw``): a scripted pusher in Cartesian space, turned into
joint targets by damped least-squares inverse kinematics on its own copy of
the model (the kinematics it knows from the MJCF; it reads only the
observation). It moves the fingertip above a point behind the block on the
line from the goal through the block, lowers it, and pushes along that line;
it lifts over the block to come round again when the block turns away.
Flaws (``demonstrators.Flaws``): ``bias`` aims at a goal offset by that many
metres (a miscalibrated goal frame: it pushes confidently to the wrong place),
``gain`` scales its Cartesian speed (slow), ``delay`` and ``noise`` and
``p_random`` as for every task.

This module does not import rclpy.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from oil_nodes.sim.demonstrators import Flaws
from oil_nodes.sim.robot import CorpusPlan, RobotTask
from oil_nodes.sim.tasks import config_path

ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
HOME = np.array([0.103, -0.075, -0.102, -2.543, -0.015, 0.897, -2.34])  # fingertip at (0.45, 0, 0.15), pointing down
BLOCK_HALF = 0.025  # m: a 5 cm cube
SUCCESS_RADIUS = 0.03  # m
TIP = "fingertip"


class PandaPush(RobotTask):
    """See the module docstring."""

    max_episode_steps = 100
    # Measured in-process, seeds 0..39: uniform-random joint targets in the spec's box
    # (evaluate.random_policy: -14.105) and the expert (-3.152, success 1.0).
    random_return = -14.105
    expert_return = -3.152
    tf_objects = ("block", "goal")
    levels = {
        "expert": Flaws(),
        "biased": Flaws(bias=0.06),
        "slow": Flaws(gain=0.3),
        "noisy": Flaws(noise=0.07),
        "delayed": Flaws(delay=4.0),
        "failing": Flaws(bias=0.12, gain=0.5),
        "random": Flaws(p_random=1.0),
    }
    # Noise is a fraction of the action box's half range (0.45-0.73 rad): 0.05 is about 0.03 rad.
    skill_path = (
        (0.0, Flaws(bias=0.15, gain=0.3, noise=0.13, p_random=1.0)),
        (0.2, Flaws(bias=0.15, gain=0.3, noise=0.13)),
        (0.5, Flaws(bias=0.08, gain=0.5, noise=0.08)),
        (0.8, Flaws(bias=0.03, gain=0.8, noise=0.04)),
        (1.0, Flaws()),
    )
    # Small enough for bags/ (mcap, zstd); `--scale 10` for training-sized ones in out/.
    corpora = CorpusPlan(labelled=2, unlabelled=2,
                         worse={"biased": 3, "slow": 3, "noisy": 2, "delayed": 2, "failing": 2, "random": 2},
                         history=10)

    @classmethod
    def spec_path(cls) -> Path:
        return config_path("panda_push")

    @classmethod
    def make(cls, spec=None):
        from oil_nodes.sim.robot import RobotSim, load_robot

        return RobotSim(cls(), load_robot(config_path("robots/panda")), spec or cls.spec_path())

    # ---- the scene ---------------------------------------------------------------

    def scene(self, spec: Any) -> None:
        import mujoco

        link7 = spec.body("panda0_link7")
        link7.add_site(name=TIP, pos=[0.0, 0.0, 0.255], size=[0.008, 0, 0])
        for i in range(7):  # links 0..6: no collisions (the hand on link7 and the fingers keep theirs)
            for geom in spec.body(f"panda0_link{i}").geoms:
                geom.contype, geom.conaffinity = 0, 0
        block = spec.worldbody.add_body(name="block", pos=[0.5, 0.0, BLOCK_HALF])
        block.add_freejoint(name="block")
        block.add_geom(name="block", type=mujoco.mjtGeom.mjGEOM_BOX, size=[BLOCK_HALF] * 3, mass=0.1,
                       friction=[0.5, 0.005, 0.0001], rgba=[0.8, 0.2, 0.2, 1])
        goal = spec.worldbody.add_body(name="goal", mocap=True, pos=[0.6, 0.0, 0.0])
        goal.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[SUCCESS_RADIUS, 0.001, 0], contype=0,
                      conaffinity=0, rgba=[0.2, 0.8, 0.2, 0.5])

    # ---- episodes ------------------------------------------------------------------

    def reset(self, sim: Any, rng: np.random.Generator) -> None:
        m, d = sim.model, sim.data
        q = HOME + rng.uniform(-0.05, 0.05, size=7)
        for name, value in zip(ARM_JOINTS, q):
            d.qpos[m.joint(name).qposadr[0]] = value
        d.ctrl[sim._ctrl_idx] = q  # the servos hold the start pose
        block = np.array([rng.uniform(0.45, 0.55), rng.uniform(-0.10, 0.10)])
        angle = rng.uniform(-np.pi / 3, np.pi / 3)
        dist = rng.uniform(0.10, 0.15)
        goal = block + dist * np.array([np.cos(angle), np.sin(angle)])
        adr = m.joint("block").qposadr[0]
        d.qpos[adr:adr + 7] = [block[0], block[1], BLOCK_HALF, 1.0, 0.0, 0.0, 0.0]
        d.mocap_pos[m.body("goal").mocapid[0]] = [goal[0], goal[1], 0.0]

    @staticmethod
    def distance(sim: Any) -> float:
        return float(np.linalg.norm(sim.data.body("block").xpos[:2] - sim.data.body("goal").xpos[:2]))

    def reward(self, sim: Any, action: np.ndarray) -> float:
        return -self.distance(sim)

    def success(self, sim: Any) -> bool:
        return self.distance(sim) < SUCCESS_RADIUS


class PushLaw:
    """The scripted expert; see the module docstring. ``law(obs, flaws) -> joint targets``."""

    Z_PUSH = 0.02  # fingertip height while pushing (block centre 0.025)
    Z_CLEAR = 0.10  # above the block
    BEHIND = BLOCK_HALF + 0.03  # where the fingertip starts a push, behind the block's centre
    SPEED = 0.30  # m/s of the fingertip
    LEAD = 3.0  # servo target ahead of the IK step: the joints' damping makes the servo lag
    DAMPING = 1e-4 * np.eye(6)  # lambda^2 of the damped least squares

    def __init__(self, task: Any):
        import mujoco

        self.model = task.model
        self.data = mujoco.MjData(self.model)
        self.dt = task.dt
        names = task.spec.observation_names()
        pos = [names.index(f"/joint_states/position/{j}") for j in ARM_JOINTS]
        self.q_idx = np.array(pos, dtype=int)
        self.block_idx = np.array([names.index(f"/tf/world/block/position.{a}") for a in "xy"])
        self.goal_idx = np.array([names.index(f"/tf/world/goal/position.{a}") for a in "xy"])
        self.qadr = np.array([self.model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self.dadr = np.array([self.model.joint(j).dofadr[0] for j in ARM_JOINTS])
        self.site = self.model.site(TIP).id
        self.jacp, self.jacr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        # Pointing straight down, fingers across the push: the home pose's orientation.
        self.data.qpos[self.qadr] = HOME
        mujoco.mj_kinematics(self.model, self.data)
        self.R_home = self.data.site_xmat[self.site].reshape(3, 3).copy()
        order = list(task.spec.action.joints)
        self.out = np.array([list(ARM_JOINTS).index(j) for j in order], dtype=int)

    def reset(self) -> None:
        pass

    def target(self, tip: np.ndarray, block: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Where the fingertip goes next (stateless: from where things are)."""
        to_goal = goal - block
        u = to_goal / max(np.linalg.norm(to_goal), 1e-6)
        perp = np.array([-u[1], u[0]])
        rel = tip[:2] - block
        along, across = rel @ u, rel @ perp
        start = block - u * self.BEHIND
        if along < -BLOCK_HALF and abs(across) < 0.012 and tip[2] < self.Z_PUSH + 0.02:
            # Behind the block, in line: push through, steering the line back onto the block.
            return np.array([*(block + u * 0.05 - perp * across), self.Z_PUSH])
        if np.linalg.norm(tip[:2] - start) < 0.012:
            return np.array([*start, self.Z_PUSH])  # above the start point: down
        if tip[2] < self.Z_CLEAR - 0.03 and np.linalg.norm(rel) < BLOCK_HALF + 0.05:
            return np.array([*tip[:2], self.Z_CLEAR])  # near the block and low: up first
        return np.array([*start, self.Z_CLEAR])

    def __call__(self, obs: np.ndarray, flaws: Flaws) -> np.ndarray:
        import mujoco

        q = obs[self.q_idx]
        block, goal = obs[self.block_idx], obs[self.goal_idx]
        if flaws.bias:
            goal = goal + flaws.bias * np.array([0.0, 1.0])  # a goal frame off by bias metres in y
        m, d = self.model, self.data
        d.qpos[self.qadr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)  # the Jacobian needs the bodies' com frames
        tip = d.site_xpos[self.site].copy()
        step = self.target(tip, block, goal) - tip
        limit = self.SPEED * self.dt * flaws.gain
        norm = np.linalg.norm(step)
        if norm > limit:
            step *= limit / norm
        # The small-angle rotation to the home orientation, sum_i R[:, i] x R_home[:, i], written out
        # (np.cross on the 3x3 took a fifth of this call).
        R, H = d.site_xmat[self.site].reshape(3, 3), self.R_home
        rot_err = 0.5 * np.array([R[1] @ H[2] - R[2] @ H[1], R[2] @ H[0] - R[0] @ H[2], R[0] @ H[1] - R[1] @ H[0]])
        mujoco.mj_jacSite(m, d, self.jacp, self.jacr, self.site)
        J = np.vstack([self.jacp[:, self.dadr], self.jacr[:, self.dadr]])
        err = np.concatenate([step, 0.5 * rot_err])
        # Damped least squares, with a drift toward the home posture in the null space (keeps the
        # elbow where it belongs): dq = z + J^T (J J^T + l^2 I)^-1 (err - J z), one 6x6 solve.
        z = 0.05 * (HOME - q)
        dq = z + J.T @ np.linalg.solve(J @ J.T + self.DAMPING, err - J @ z)
        return (q + self.LEAD * dq)[self.out]


PandaPush.expert_law = PushLaw
