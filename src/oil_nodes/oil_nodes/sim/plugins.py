"""Task plugins: a simulated task is a Python class found through the entry point
group ``oil_nodes.tasks``, so a user's own package adds one without editing oil.

    # the user's setup.py (or pyproject's [project.entry-points."oil_nodes.tasks"])
    entry_points={"oil_nodes.tasks": ["my_push = my_pkg.tasks:MyPush"]}

    ros2 run oil_nodes sim_bridge --ros-args -p task:=my_push

Two kinds, one interface (``TaskPlugin.make(spec) -> task``):

* ``RobotTask``: a robot description (``robot.py``: the MJCF, the commanded
  actuators, /tf bodies, cameras, rates) plus what the model does not say: the
  objects the task adds to the scene (``scene``), the seeded reset within
  ranges (``reset``), ``reward``, ``success`` and ``terminated``. Its demonstrators
  (``expert_law``, ``levels``, ``skill_path``) and corpus plan (``corpora``) live on
  the same class: one task, one place.
* ``GymnasiumTask``: one row of ``tasks.TASKS`` (a gymnasium MuJoCo env with its
  own reset and reward); the six built-in tasks are these, registered in
  oil_nodes' setup.py through the same group.

Files a plugin names (``robot``, ``spec``) are relative to the module that
defines the class, so a plugin package carries its YAML beside its code.

Lookup: ``importlib.metadata.entry_points(group="oil_nodes.tasks")``; the
entry point's name is the task's name. The built-in tasks are also known when
oil_nodes runs from a source tree without installed metadata. Two distributions
registering one name is an error naming both (no silent shadowing).

This module does not import rclpy.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Mapping
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from oil_nodes.spec import TaskSpec

GROUP = "oil_nodes.tasks"

# The built-in tasks (name -> "module:attribute"), as setup.py registers them.
BUILTIN: dict[str, str] = {
    "reacher": "oil_nodes.sim.tasks:Reacher",
    "reacher_camera": "oil_nodes.sim.tasks:ReacherCamera",
    "inverted_double_pendulum": "oil_nodes.sim.tasks:InvertedDoublePendulum",
    "hopper": "oil_nodes.sim.tasks:Hopper",
    "walker2d": "oil_nodes.sim.tasks:Walker2d",
    "halfcheetah": "oil_nodes.sim.tasks:HalfCheetah",
    "ant": "oil_nodes.sim.tasks:Ant",
    "panda_push": "oil_nodes.sim.arm:PandaPush",
}


class TaskPlugin:
    """The interface of a task plugin: ``make(spec)`` builds the task that
    ``sim_bridge``, the demonstrators and the evaluator drive."""

    name: ClassVar[str] = ""  # set from the entry point's name when empty

    @classmethod
    def make(cls, spec: TaskSpec | str | Path | None = None) -> Any:
        raise NotImplementedError

    @classmethod
    def spec_path(cls) -> Path:
        """The task's own spec YAML."""
        raise NotImplementedError

    @classmethod
    def expert_spec_path(cls) -> Path:
        """The spec the demonstrators act on (the task's own unless privileged)."""
        return cls.spec_path()

    @classmethod
    def reference_returns(cls) -> tuple[float, float]:
        """(random, expert) returns: the 0 and 100 of the normalized score."""
        raise NotImplementedError

    @classmethod
    def normalized_score(cls, ret: float) -> float:
        """100 * (ret - random) / (expert - random), without building the task."""
        r, e = cls.reference_returns()
        return 100.0 * (float(ret) - r) / (e - r)


class GymnasiumTask(TaskPlugin):
    """A built-in task: one row of ``tasks.TASKS`` (its ``name``)."""

    @classmethod
    def make(cls, spec: TaskSpec | str | Path | None = None) -> Any:
        from oil_nodes.sim.tasks import TASKS, SimTask

        return SimTask(TASKS[cls.name], spec)

    @classmethod
    def spec_path(cls) -> Path:
        from oil_nodes.sim.tasks import config_path

        return config_path(cls.name)

    @classmethod
    def expert_spec_path(cls) -> Path:
        from oil_nodes.sim.tasks import TASKS, config_path

        return config_path(TASKS[cls.name].expert_spec or cls.name)

    @classmethod
    def reference_returns(cls) -> tuple[float, float]:
        from oil_nodes.sim.tasks import TASKS

        return TASKS[cls.name].random_return, TASKS[cls.name].expert_return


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
        from oil_nodes.sim.robot import RobotSim, load_robot

        if not cls.robot:
            raise ValueError(f"task {cls.name}: the plugin class {cls.__qualname__} names no robot description")
        return RobotSim(cls(), load_robot(cls.resolve(cls.robot)), spec or cls.spec_path())


def _load(name: str, target: str, where: str) -> type[TaskPlugin]:
    module, _, attr = target.partition(":")
    try:
        obj = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ImportError(f"task {name!r} ({where}): cannot load {target}: {exc}") from exc
    if not (isinstance(obj, type) and issubclass(obj, TaskPlugin)):
        raise TypeError(f"task {name!r} ({where}): {target} is not a subclass of oil_nodes.sim.plugins.TaskPlugin")
    if not obj.name:
        obj.name = name
    elif obj.name != name:
        raise ValueError(f"task {name!r} ({where}): {target} calls itself {obj.name!r}")
    return obj


def task_entry_points() -> dict[str, tuple[str, str]]:
    """name -> ("module:attribute", where it is registered) of every known task."""
    found: dict[str, tuple[str, str]] = {}
    for ep in entry_points(group=GROUP):
        dist = ep.dist.name if ep.dist is not None else "?"
        where = f"entry point of {dist}"
        if ep.name in found and found[ep.name][0] != ep.value:
            raise ValueError(f"task {ep.name!r} is registered twice: {found[ep.name][0]} ({found[ep.name][1]}) "
                             f"and {ep.value} ({where})")
        found[ep.name] = (ep.value, where)
    for name, target in BUILTIN.items():
        found.setdefault(name, (target, "built in"))
    return found


def task_names() -> list[str]:
    return sorted(task_entry_points())


def task_plugin(name: str) -> type[TaskPlugin]:
    """The plugin class of task ``name``."""
    known = task_entry_points()
    if name not in known:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(sorted(known))} "
                       f"(a package adds one through the entry point group {GROUP})")
    target, where = known[name]
    return _load(name, target, where)
