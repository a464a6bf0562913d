"""The demonstration corpora recorded into bags/: which episode, seed, level and label.

Two kinds per task (see docs/datasets-and-checkpoints.md, "Bundled bags"):
  * ``mixed`` (the DWBC setting): a few expert episodes labelled expert, the
    rest unlabelled: some more expert ones and many systematically worse.
  * ``history`` (the COIL "final dataset" setting): unlabelled episodes of
    steadily improving behaviour, skill rising linearly from about random to
    the expert, as the replay history of a learning agent would hold them.
``scale`` multiplies the episode counts (1: the small corpora committed in
bags/; larger ones are regenerated on demand). Everything is deterministic:
episode i of a corpus always has the same seed, level and label.
"""

from __future__ import annotations

from dataclasses import dataclass

CORPORA = ("mixed", "history")


@dataclass(frozen=True)
class PlannedEpisode:
    seed: int
    level: str  # a demonstrator level or "skill:<s>"
    label: str  # "expert" or "unlabelled"


# Per task: (labelled expert, unlabelled expert, {worse level: count}) of a mixed
# corpus, and the number of history episodes, at scale 1. The pendulum's
# episodes are 20 times longer than the reacher's, so its corpora hold fewer.
MIXED = {
    "reacher": (2, 4, {"biased": 6, "low_gain": 6, "delayed": 6, "noisy": 3, "random": 3}),
    "inverted_double_pendulum": (1, 1, {"biased": 2, "low_gain": 2, "delayed": 3, "noisy": 1, "random": 2}),
    # Camera frames make its bags ~20x larger per step: the committed corpora are small
    # (`make bags-large` for training-sized ones).
    "reacher_camera": (2, 2, {"biased": 2, "low_gain": 2, "delayed": 2, "noisy": 1, "random": 1}),
}
HISTORY = {"reacher": 30, "inverted_double_pendulum": 10, "reacher_camera": 10}
SEED_BASE = {"mixed": 10_000, "history": 20_000}  # apart from evaluation seeds 0..999


def _add_plugin_plan(task: str) -> None:
    """A task plugin's ``corpora`` (robot.CorpusPlan) into MIXED and HISTORY, or KeyError."""
    from oil_nodes.sim.plugins import task_plugin

    try:
        own = getattr(task_plugin(task), "corpora", None)
    except KeyError:
        own = None
    if own is None:
        raise KeyError(f"no corpus plan for task {task!r}; known: {', '.join(MIXED)} and task plugins with corpora")
    MIXED[task] = (own.labelled, own.unlabelled, dict(own.worse))
    HISTORY[task] = own.history


def plan(task: str, corpus: str, scale: int = 1) -> list[PlannedEpisode]:
    if corpus not in CORPORA:
        raise ValueError(f"corpus {corpus!r} is not one of {', '.join(CORPORA)}")
    if task not in MIXED:
        _add_plugin_plan(task)
    base = SEED_BASE[corpus]
    if corpus == "history":
        n = HISTORY[task] * scale
        return [PlannedEpisode(base + i, f"skill:{i / (n - 1):.4f}", "unlabelled") for i in range(n)]
    labelled, unlabelled, worse = MIXED[task]
    levels = [("expert", "expert")] * (labelled * scale) + [("expert", "unlabelled")] * (unlabelled * scale)
    # Interleave the worse levels so that any prefix of the corpus is mixed too.
    rounds = max(worse.values()) * scale
    for r in range(rounds):
        for level, count in worse.items():
            if r < count * scale:
                levels.append((level, "unlabelled"))
    return [PlannedEpisode(base + i, level, label) for i, (level, label) in enumerate(levels)]
