"""Task plugins: a simulated task is a Python class found through the entry point
group ``oil_nodes.tasks``, so a user's own package adds one without editing oil.

    # the user's setup.py (or pyproject's [project.entry-points."oil_nodes.tasks"])
    entry_points={"oil_nodes.tasks": ["my_push = my_pkg.tasks:MyPush"]}

    ros2 run oil_nodes sim_bridge --ros-args -p task:=my_push

Two kinds, one interface (``TaskPlugin.make(spec) -> task``):

* ``robot.RobotTask``: a robot description (``robot.py``: the MJCF, the commanded
  actuators, /tf bodies, cameras, rates) plus what the model does not say: the
  objects the task adds to the scene (``scene``), the seeded reset within
  ranges (``reset``), ``reward``, ``success`` and ``terminated``. Its demonstrators
  (``expert_law``, ``levels``, ``skill_path``) and corpus plan (``corpora``) live on
  the same class: one task, one place.
* ``tasks.GymnasiumTask``: one row of ``tasks.TASKS`` (a gymnasium MuJoCo env with its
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
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, ClassVar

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
