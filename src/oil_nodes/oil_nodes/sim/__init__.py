"""MuJoCo tasks, demonstrators of known quality, and in-process evaluation.

ROS-free: the ``sim_bridge`` and demonstrator nodes (oil_nodes.nodes) put
these on topics.

    from oil_nodes.sim import make_task, make_demonstrator, evaluate
    task = make_task("reacher")
    summary = evaluate(task, make_demonstrator("reacher", "expert"), seeds=20)
    summary.normalized_score   # ~100
"""

# Headless GL for camera tasks: must be chosen before anything imports mujoco.
from oil_nodes.sim.render import default_gl

default_gl()

from oil_nodes.sim.demonstrators import (  # noqa: E402
    LEVELS,
    Demonstrator,
    Flaws,
    level_flaws,
    make_demonstrator,
    make_flawed_demonstrator,
    make_skill_demonstrator,
    skill_flaws,
)
from oil_nodes.sim.evaluate import EpisodeResult, EvaluationSummary, evaluate, random_policy, run_episode  # noqa: E402
from oil_nodes.sim.tasks import BUNDLED, LOCOMOTION, TASKS, SimTask, StepResult, TaskDef, config_path, make_task  # noqa: E402

__all__ = [
    "BUNDLED",
    "LEVELS",
    "LOCOMOTION",
    "TASKS",
    "Demonstrator",
    "EpisodeResult",
    "EvaluationSummary",
    "Flaws",
    "SimTask",
    "StepResult",
    "TaskDef",
    "config_path",
    "evaluate",
    "level_flaws",
    "make_demonstrator",
    "make_flawed_demonstrator",
    "make_skill_demonstrator",
    "make_task",
    "random_policy",
    "run_episode",
    "skill_flaws",
]
