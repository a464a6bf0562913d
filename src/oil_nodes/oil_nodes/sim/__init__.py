"""MuJoCo tasks, demonstrators of known quality, and in-process evaluation.

ROS-free: the ``sim_bridge`` and demonstrator nodes (oil_nodes.nodes) put
these on topics.

    from oil_nodes.sim import make_task, make_demonstrator, evaluate
    task = make_task("reacher")
    summary = evaluate(task, make_demonstrator("reacher", "expert"), seeds=20)
    summary.normalized_score   # ~100
"""

from oil_nodes.sim.demonstrators import (
    LEVELS,
    Demonstrator,
    Flaws,
    level_flaws,
    make_demonstrator,
    make_flawed_demonstrator,
    make_skill_demonstrator,
    skill_flaws,
)
from oil_nodes.sim.evaluate import EpisodeResult, EvaluationSummary, evaluate, random_policy, run_episode
from oil_nodes.sim.tasks import BUNDLED, LOCOMOTION, TASKS, SimTask, StepResult, TaskDef, config_path, make_task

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
