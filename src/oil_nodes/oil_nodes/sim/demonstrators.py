"""Demonstrators of known quality: an analytic expert per task, and flawed versions.

A demonstrator acts on the spec's observation vector, as a learned policy
would (it never reads the simulator state); what it knows of the robot it took
from the model once, at design time (link lengths, the linearised dynamics).

Experts
  * reacher: inverse kinematics of the 2-link arm to the target point, then a
    joint-space PD law on the IK joint angles; the gains are tuned for the
    task's reward (-distance - |a|^2), see ``REACHER_GAINS``.
  * inverted_double_pendulum: discrete LQR on the model linearised at the
    upright equilibrium (``mujoco.mjd_transitionFD``, held over the control
    period, ``scipy.linalg.solve_discrete_are``).

Flaws (``Flaws``), systematic rather than zero-mean where it matters, since
behaviour cloning averages zero-mean noise away but not a bias:
  * bias:     reacher aims at a point offset from the target by ``bias`` metres
              (always the same direction, ``REACHER_BIAS_DIRECTION``: a
              miscalibrated target frame); the pendulum's cart velocity reads
              ``bias`` m/s too low and the position estimate integrates it (an
              odometry drift), so the balancing cart creeps at ``bias`` m/s
              until it hits the end of the rail and the poles fall: a constant
              offset in a pole angle or the cart position would only shift the
              cart's resting place, which the reward hardly charges;
  * gain:     feedback gains scaled by ``gain`` (sluggish, or unstable);
  * delay:    acts on the observation ``delay`` control steps old; a fractional
              delay interpolates linearly between the two neighbouring
              observations (the balancing task loses the poles at a one-step,
              50 ms delay, so its levels need fractions);
  * noise:    zero-mean Gaussian action noise, std as a fraction of the half
              range;
  * p_random: each step, with this probability, a uniform random action.

Levels (``LEVELS``): named flaw sets per task, tuned so the normalized
scores spread over 0..100 (measured by ``benchmarks/levels_bench.py``).
A continuous ``skill`` in [0, 1] (level ``"skill:0.35"``, or
``make_skill_demonstrator``) moves along a path through flaw space
(``SKILL_PATH``) from about random at 0 to the expert at 1, every flaw fading
together, the score rising about linearly: a steadily improving learner, for
learning-history corpora.

This module does not import rclpy.
"""

from __future__ import annotations

import copy
import functools
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from oil_nodes.spec import TaskSpec, checked_vector

# --------------------------------------------------------------------------
# Flaws and levels.


@dataclass(frozen=True)
class Flaws:
    bias: float = 0.0
    gain: float = 1.0
    delay: float = 0.0
    noise: float = 0.0
    p_random: float = 0.0

    def __post_init__(self) -> None:
        if self.gain < 0 or self.delay < 0 or self.noise < 0 or not 0 <= self.p_random <= 1:
            raise ValueError(f"invalid flaws {self}")


LEVELS: dict[str, str] = {
    "expert": "the analytic expert (IK + PD for reaching, LQR for balancing)",
    "biased": "the expert aiming at a wrong setpoint: reacher goal offset, pendulum pole angle offset",
    "low_gain": "the expert with its feedback gains scaled down (sluggish or marginally stable)",
    "delayed": "the expert acting on an observation several control steps old",
    "noisy": "the expert plus zero-mean Gaussian action noise",
    "random": "uniform random actions within the limits",
}

# Per task: the flaws of each level, tuned so that the levels spread over the
# normalized score (the table printed by benchmarks/levels_bench.py).
# In the reacher, any behaviour that spends little effort scores >= ~60 (doing
# nothing scores ~77: the reward is dominated by the |a|^2 of a random policy),
# so a wrong goal or a sluggish arm stays in the 80s; only wasted effort
# (oscillation from delay, noise) goes lower.
LEVEL_FLAWS: dict[str, dict[str, Flaws]] = {
    "reacher": {
        "expert": Flaws(),
        "biased": Flaws(bias=0.20),
        "low_gain": Flaws(gain=0.05),
        "delayed": Flaws(delay=5.0),
        "noisy": Flaws(noise=0.55),
        "random": Flaws(p_random=1.0),
    },
    "inverted_double_pendulum": {
        "expert": Flaws(),
        "biased": Flaws(bias=0.05),
        "low_gain": Flaws(gain=0.54),
        "delayed": Flaws(delay=0.39),
        "noisy": Flaws(noise=0.21),
        "random": Flaws(p_random=1.0),
    },
}

# The skill knob: a piecewise-linear path through flaw space from about random
# (skill 0) to the expert (skill 1), anchored so the normalized score rises
# roughly linearly with skill (measured by benchmarks/levels_bench.py).
# Several flaws fade together, as in a learner that improves on every count.
# The pendulum's survival time under the cart drift is about 1/bias seconds,
# hence the anchors bias ~ 1 / (50 s) at skill s.
SKILL_PATH: dict[str, tuple[tuple[float, Flaws], ...]] = {
    "reacher": (
        (0.0, Flaws(bias=0.20, gain=0.1, noise=0.5, p_random=1.0)),
        (0.2, Flaws(bias=0.20, gain=0.1, noise=0.5)),
        (0.4, Flaws(bias=0.15, gain=0.2, noise=0.4)),
        (0.6, Flaws(bias=0.10, gain=0.3, noise=0.3)),
        (0.8, Flaws(bias=0.05, gain=0.5, noise=0.2)),
        (1.0, Flaws()),
    ),
    "inverted_double_pendulum": (
        (0.0, Flaws(bias=0.20, noise=0.1, p_random=1.0)),
        (0.1, Flaws(bias=0.20, noise=0.09)),
        (0.2, Flaws(bias=0.105, noise=0.08)),
        (0.4, Flaws(bias=0.051, noise=0.06)),
        (0.6, Flaws(bias=0.034, noise=0.04)),
        (0.8, Flaws(bias=0.0252, noise=0.02)),
        (0.9, Flaws(bias=0.0222, noise=0.01)),
        (1.0, Flaws()),
    ),
}


# The camera reacher is the reacher behind a camera: the same demonstrators, acting
# on the reacher's spec (the target point: a privileged expert, see tasks.py).
LEVEL_FLAWS["reacher_camera"] = LEVEL_FLAWS["reacher"]
SKILL_PATH["reacher_camera"] = SKILL_PATH["reacher"]


def _plugin_table(task_name: str, attribute: str) -> Any:
    """A task plugin's own demonstrator table (``levels``, ``skill_path``, ``expert_law``),
    or None: the built-in tasks keep theirs in this module's tables."""
    from oil_nodes.sim.plugins import task_plugin

    try:
        return getattr(task_plugin(task_name), attribute, None) or None
    except KeyError:
        return None


def has_demonstrators(task_name: str) -> bool:
    """Whether ``task_name`` has a scripted expert and levels (a built-in table's, or its plugin's)."""
    return task_name in LEVEL_FLAWS or bool(_plugin_table(task_name, "levels"))


def skill_flaws(task_name: str, skill: float) -> Flaws:
    """The flaws at ``skill`` in [0, 1], interpolated linearly along
    ``SKILL_PATH[task]`` (or the plugin's ``skill_path``; 0 about random, 1 the expert)."""
    skill = float(skill)
    if not 0.0 <= skill <= 1.0:
        raise ValueError(f"skill must be in [0, 1], got {skill}")
    path = SKILL_PATH.get(task_name) or _plugin_table(task_name, "skill_path")
    if not path:
        raise KeyError(f"no skill path for task {task_name!r}; known: {', '.join(sorted(SKILL_PATH))}")
    for (s0, f0), (s1, f1) in zip(path, path[1:]):
        if s0 <= skill <= s1:
            w = (skill - s0) / (s1 - s0)
            mix = lambda a, b: (1.0 - w) * a + w * b  # noqa: E731
            return Flaws(
                bias=mix(f0.bias, f1.bias),
                gain=mix(f0.gain, f1.gain),
                delay=mix(f0.delay, f1.delay),
                noise=mix(f0.noise, f1.noise),
                p_random=mix(f0.p_random, f1.p_random),
            )
    raise AssertionError(f"SKILL_PATH[{task_name!r}] does not cover {skill}")


def level_flaws(task_name: str, level: str) -> Flaws:
    """The flaws of a named level, or of ``"skill:<s>"``."""
    levels = LEVEL_FLAWS.get(task_name) or _plugin_table(task_name, "levels")
    if not levels:
        raise KeyError(f"no demonstrator for task {task_name!r}; known: {', '.join(sorted(LEVEL_FLAWS))}")
    if level.startswith("skill:"):
        try:
            s = float(level.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"level {level!r}: expected skill:<number in [0, 1]>") from None
        return skill_flaws(task_name, s)
    if level not in levels:
        raise KeyError(f"unknown level {level!r} for {task_name}; known: {', '.join(levels)} or skill:<0..1>")
    return levels[level]


# --------------------------------------------------------------------------
# Reading the observation vector by name.


def _indices(spec: TaskSpec, names: list[str]) -> np.ndarray:
    have = spec.observation_names()
    missing = [n for n in names if n not in have]
    if missing:
        raise ValueError(f"spec {spec.task!r}: the demonstrator needs observation(s) {missing}; it has {have}")
    return np.array([have.index(n) for n in names], dtype=int)


def _joint_obs(spec: TaskSpec, joints: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    src = next(s for s in spec.observation if s.is_named)
    pos = _indices(spec, [f"{src.topic}/position/{j}" for j in joints])
    vel = _indices(spec, [f"{src.topic}/velocity/{j}" for j in joints])
    return pos, vel


# --------------------------------------------------------------------------
# The expert control laws. Each is designed once per task from the model and
# maps (observation, flaws) -> action in the spec's action order (unclipped).


# Joint-space PD gains, (kp, kd) per joint [joint0, joint1], tuned by
# Nelder-Mead on the mean return of seeds 0..29 (held-out seeds 100..199 gave
# the same return to 0.2).
REACHER_GAINS = {"kp": (0.325, 0.260), "kd": (0.0548, 0.0495)}
REACHER_BIAS_DIRECTION = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4)])
REACHER_ELBOW_LIMIT = 2.95  # rad, inside joint1's +-3.0 range


class ReacherLaw:
    """IK to the (possibly biased) target, then PD in joint space."""

    JOINTS = ("joint0", "joint1")

    def __init__(self, task: Any):
        m = task.model
        # Link lengths from the model: body1 sits l1 from joint0, the fingertip l2 from joint1.
        self.l1 = float(np.linalg.norm(m.body("body1").pos[:2]))
        self.l2 = float(np.linalg.norm(m.body("fingertip").pos[:2]))
        self.base = np.array(m.body("body0").pos[:2], dtype=float)
        spec = task.spec
        self.pos, self.vel = _joint_obs(spec, self.JOINTS)
        tsrc = next(s for s in spec.observation if not s.is_named)
        self.target = _indices(spec, [f"{tsrc.topic}/point.x", f"{tsrc.topic}/point.y"])
        self.out = np.array([self.JOINTS.index(j) for j in spec.action.joints], dtype=int)
        self.kp = np.array(REACHER_GAINS["kp"])
        self.kd = np.array(REACHER_GAINS["kd"])
        self.reset()

    def reset(self) -> None:
        self._goal: np.ndarray | None = None  # the point the current plan aims at
        self._q_goal = np.zeros(2)

    def ik(self, goal: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Joint angles putting the fingertip at ``goal``: of the two elbow
        branches the one nearer ``q`` (joint0 unwrapped next to q[0])."""
        x, y = goal - self.base
        c = (x * x + y * y - self.l1**2 - self.l2**2) / (2 * self.l1 * self.l2)
        elbow = np.arccos(np.clip(c, -1.0, 1.0))
        best = None
        for q1 in (elbow, -elbow):
            q1 = float(np.clip(q1, -REACHER_ELBOW_LIMIT, REACHER_ELBOW_LIMIT))
            q0 = np.arctan2(y, x) - np.arctan2(self.l2 * np.sin(q1), self.l1 + self.l2 * np.cos(q1))
            q0 = q[0] + (q0 - q[0] + np.pi) % (2 * np.pi) - np.pi
            cand = np.array([q0, q1])
            dist = float(np.abs(cand - q).sum())
            if best is None or dist < best[0]:
                best = (dist, cand)
        return best[1]

    def __call__(self, obs: np.ndarray, flaws: Flaws) -> np.ndarray:
        q, dq = obs[self.pos], obs[self.vel]
        goal = obs[self.target] + flaws.bias * REACHER_BIAS_DIRECTION
        # Plan once per target (the target moves only between episodes), so the
        # elbow branch does not flip while the arm moves.
        if self._goal is None or np.abs(goal - self._goal).max() > 1e-4:
            self._goal = goal.copy()
            self._q_goal = self.ik(goal, q)
        u = flaws.gain * (self.kp * (self._q_goal - q) - self.kd * dq)
        return u[self.out]


# State and control weights of the pendulum LQR, state (slider, hinge, hinge2,
# their velocities). Pole angles weigh most (the reward charges the tip height).
PENDULUM_Q = (1.0, 100.0, 100.0, 1.0, 1.0, 1.0)
PENDULUM_R = 1.0


def linearize(task: Any, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the control-period map x' = A x + B u at qpos = qvel = 0,
    ctrl = 0, with x = (qpos, qvel) in the model's dof order.

    ``mujoco.mjd_transitionFD`` does not support the RK4 integrator these
    models use, so it runs on a copy of the model with the semi-implicit Euler
    integrator and a 0.1 ms step, which gives the continuous-time Jacobians
    (qacc w.r.t. state and control); the control period (``frame_skip``
    steps, control held) is then the exact zero-order-hold discretisation.
    Checked against central differences of the real RK4 control step in
    tests/unit/test_sim.py.
    """
    import mujoco
    import scipy.linalg

    m = copy.deepcopy(task.model)
    h = 1e-4
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    m.opt.timestep = h
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    nv, nu = m.nv, m.nu
    nx = 2 * nv
    A1 = np.zeros((nx, nx))
    B1 = np.zeros((nx, nu))
    mujoco.mjd_transitionFD(m, d, eps, True, A1, B1, None, None)
    # Euler: v' = v + h qacc(x, u); so dqacc/dx = (dv'/dx - [0 I]) / h.
    Ac = np.zeros((nx, nx))
    Ac[:nv, nv:] = np.eye(nv)
    Ac[nv:, :] = (A1[nv:, :] - np.hstack([np.zeros((nv, nv)), np.eye(nv)])) / h
    Bc = np.zeros((nx, nu))
    Bc[nv:] = B1[nv:] / h
    M = np.zeros((nx + nu, nx + nu))
    M[:nx, :nx] = Ac
    M[:nx, nx:] = Bc
    E = scipy.linalg.expm(M * task.dt)
    return E[:nx, :nx], E[:nx, nx:]


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Discrete infinite-horizon LQR: u = -K x."""
    import scipy.linalg

    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


class PendulumLaw:
    """u = -K (x_est - x_ref): LQR about upright. With ``bias`` b the cart's
    velocity estimate is b too low and its position estimate integrates that
    (x_est = x - b t), so the controller carries the cart along at b m/s."""

    def __init__(self, task: Any):
        import mujoco

        m = task.model
        dof_joint = [int(m.dof_jntid[i]) for i in range(m.nv)]
        joints = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in dof_joint)
        pos, vel = _joint_obs(task.spec, joints)
        self.state = np.concatenate([pos, vel])
        A, B = linearize(task)
        self.K = lqr_gain(A, B, np.diag(PENDULUM_Q), np.array([[PENDULUM_R]]))
        self.A, self.B = A, B
        self.dt = task.dt
        cart = joints.index("slider")
        self.drift_pos = np.zeros(2 * m.nv)
        self.drift_pos[cart] = 1.0
        self.drift_vel = np.zeros(2 * m.nv)
        self.drift_vel[m.nv + cart] = 1.0
        self.reset()

    def reset(self) -> None:
        self._steps = 0  # control steps since the episode started (the drift clock)

    def __call__(self, obs: np.ndarray, flaws: Flaws) -> np.ndarray:
        t = self._steps * self.dt
        self._steps += 1
        x = obs[self.state] - flaws.bias * (t * self.drift_pos + self.drift_vel)
        return -flaws.gain * (self.K @ x)


EXPERT_LAWS: dict[str, Callable[[Any], Any]] = {
    "reacher": ReacherLaw,
    "reacher_camera": ReacherLaw,
    "inverted_double_pendulum": PendulumLaw,
}


@functools.cache
def _design(task_name: str) -> tuple[Any, TaskSpec, np.ndarray, np.ndarray]:
    """The expert law of a task, designed once from its model (cached), on the
    spec it acts on (a camera task's: the privileged ``expert_spec``)."""
    from oil_nodes.sim.tasks import expert_config, make_task

    law_class = EXPERT_LAWS.get(task_name) or _plugin_table(task_name, "expert_law")
    if law_class is None:
        raise KeyError(f"no expert for task {task_name!r}; known: {', '.join(sorted(EXPERT_LAWS))} "
                       f"and task plugins with an expert_law")
    task = make_task(task_name, expert_config(task_name))
    try:
        law = law_class(task)
        return law, task.spec, task.action_low.copy(), task.action_high.copy()
    finally:
        task.close()


# --------------------------------------------------------------------------
# The demonstrator.


class Demonstrator:
    """Expert law + flaws. ``reset(seed)`` at every episode start (it clears
    the delay line and reseeds the noise); ``act(obs)`` -> action within limits.

    Episodes are deterministic in (the demonstrator's seed, the episode seed).
    Call ``reset`` at every episode start: besides the delay line and the
    noise, it restarts the reacher's plan and the pendulum's drift clock.
    """

    def __init__(self, task_name: str, level: str, flaws: Flaws, seed: int = 0):
        law, spec, low, high = _design(task_name)
        self.task_name = task_name
        self.level = level
        self.flaws = flaws
        self.spec = spec
        self.low, self.high = low, high
        self.seed = int(seed)
        self._law = copy.deepcopy(law)  # the law holds per-episode plan state
        self._delay: deque[np.ndarray] = deque(maxlen=int(np.ceil(flaws.delay)) + 1)
        self.reset(None)

    def reset(self, seed: int | None = None) -> None:
        entropy = [self.seed] if seed is None else [self.seed, int(seed)]
        self._rng = np.random.default_rng(np.random.SeedSequence(entropy))
        self._delay.clear()
        self._law.reset()

    def act(self, obs: Any) -> np.ndarray:
        obs = checked_vector(obs, self.spec.obs_dim, f"{self.task_name} demonstrator: observation")
        f = self.flaws
        self._delay.append(obs)
        a = np.asarray(self._law(self._delayed(f.delay), f), dtype=np.float64)
        half = 0.5 * (self.high - self.low)
        # Draw every random number every step, so the streams do not depend on branches.
        noise = self._rng.standard_normal(a.shape)
        coin = self._rng.random()
        uniform = self._rng.uniform(self.low, self.high)
        if f.noise:
            a = a + f.noise * half * noise
        if coin < f.p_random:
            a = uniform
        return np.clip(a, self.low, self.high)

    __call__ = act

    def _delayed(self, delay: float) -> np.ndarray:
        """The observation ``delay`` steps old (linear between neighbours; the
        oldest one held while the line fills at the start of an episode)."""
        line, k = self._delay, int(np.floor(delay))
        frac = delay - k
        newest = len(line) - 1
        a = line[max(newest - k, 0)]
        if frac == 0.0:
            return a
        b = line[max(newest - k - 1, 0)]
        return (1.0 - frac) * a + frac * b

    def __repr__(self) -> str:
        return f"Demonstrator({self.task_name!r}, level={self.level!r}, flaws={self.flaws}, seed={self.seed})"


def make_demonstrator(task_name: str, level: str = "expert", seed: int = 0) -> Demonstrator:
    """A demonstrator of ``level`` (a key of ``LEVELS``, or ``"skill:<0..1>"``)."""
    return Demonstrator(task_name, level, level_flaws(task_name, level), seed)


def make_skill_demonstrator(task_name: str, skill: float, seed: int = 0) -> Demonstrator:
    """A demonstrator at ``skill`` in [0, 1] (0 about random, 1 the expert)."""
    return Demonstrator(task_name, f"skill:{float(skill):g}", skill_flaws(task_name, skill), seed)


def make_flawed_demonstrator(task_name: str, seed: int = 0, **flaws: Any) -> Demonstrator:
    """A demonstrator with explicit flaws, e.g. ``bias=0.05, delay=2``."""
    return Demonstrator(task_name, "custom", replace(Flaws(), **flaws), seed)
