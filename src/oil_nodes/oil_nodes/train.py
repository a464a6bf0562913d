"""Training jobs without ROS: dataset in, checkpoint out, resumable when stopped.

Algorithms by name: ``bc`` (all data), ``bc_expert`` (expert-labelled
episodes), ``bc_topk`` (top k% of episodes by return), ``coil``, ``dwbc``,
``bcnd``. ``config`` holds the algorithm's hyperparameters (its Config
dataclass in oil_nodes/learn/; unknown keys are refused by name).

A job that is stopped (``should_stop`` returns True: Ctrl-C, SIGTERM, a
cancelled goal) writes a resumable checkpoint beside the output,
``<output stem>.resume.safetensors``; ``train(..., resume=that)`` continues
where it stopped and ends with the same weights as an uninterrupted run of
the same seed. A finished job writes ``output`` and removes the resumable one.

``seeds=[0, 1, 2]`` trains those seeds together, as one batched model (see
``oil_nodes.learn.base``), and writes one ordinary checkpoint per seed:
``output`` with ``{seed}`` in its name replaced by the seed, or
``<stem>.seed<k>.safetensors`` beside it (``seed_output``). Each seed ends as
a single run of that seed would; a stopped batch writes each seed's
resumable checkpoint, and ``resume`` takes them back (one path per seed, or
one with ``{seed}`` in it).

``checkpoint_every=N`` also writes the resumable checkpoint(s) every N steps
(of the first seed) while training, so a job killed outright (SIGKILL, power
loss) loses at most N steps: ``resume`` from them ends, bit for bit, as an
undisturbed run (the run is only paused and continued in the same process to
write them). ``resume="auto"`` resumes from ``output``'s resumable
checkpoint(s) where they exist and starts afresh where they do not: rerunning
a killed job's command with it continues the job.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from oil_nodes import learn
from oil_nodes.checkpoint import Checkpoint, CheckpointError, save_checkpoint
from oil_nodes.dataset import Dataset, DatasetError
from oil_nodes.learn.data import completed_median, failed_episodes, returns_and_terminations

# name -> (algorithm of oil_nodes.learn, the config defaults the name implies)
ALGORITHMS = {
    "bc": ("bc", {"variant": "all"}),
    "bc_expert": ("bc", {"variant": "expert"}),
    "bc_topk": ("bc", {"variant": "topk"}),
    "coil": ("coil", {}),
    "dwbc": ("dwbc", {}),
    "bcnd": ("bcnd", {}),
}
NEEDS_EXPERT = {"bc_expert", "dwbc"}
NEEDS_UNLABELLED = {"dwbc"}


class TrainError(ValueError):
    """The job cannot run as configured; the message says what to change."""


def algorithm_class(name: str):
    if name not in ALGORITHMS:
        raise TrainError(f"algorithm {name!r} is not one of {', '.join(ALGORITHMS)}")
    return learn.algorithm_class(ALGORITHMS[name][0])


def resumable_path(output: str | Path) -> Path:
    output = Path(output)
    return output.with_name(output.name.removesuffix(".safetensors") + ".resume.safetensors")


def seed_output(output: str | Path, seed: int, seeds: Sequence[int]) -> Path:
    """Where ``seed``'s checkpoint goes in a run of ``seeds``: ``output`` itself for a
    single seed (``{seed}`` in it filled in), else ``{seed}`` filled in or
    ``.seed<k>`` before the suffix."""
    output = Path(output)
    if "{seed}" in output.name:
        return output.with_name(output.name.replace("{seed}", str(seed)))
    if len(seeds) == 1:
        return output
    stem = output.name.removesuffix(".safetensors")
    return output.with_name(f"{stem}.seed{seed}.safetensors")


def _resume_paths(resume: str | Path | Sequence[str | Path] | None, seeds: Sequence[int],
                  output: str | Path) -> list[Path] | None:
    if resume == "auto":  # the job's own resumable checkpoints, if a killed or stopped run left them
        paths = [resumable_path(seed_output(output, s, seeds)) for s in seeds]
        return paths if all(p.is_file() for p in paths) else None
    if resume is None or resume == "" or (not isinstance(resume, (str, Path)) and len(resume) == 0):
        return None
    if isinstance(resume, (str, Path)):
        if "{seed}" in Path(resume).name or len(seeds) == 1:
            return [seed_output(resume, s, [s]) for s in seeds]
        raise TrainError(f"resume {resume}: a run of {len(seeds)} seeds resumes from one checkpoint per seed "
                         f"(a list, or a path with {{seed}} in its name)")
    paths = [Path(p) for p in resume]
    if len(paths) != len(seeds):
        raise TrainError(f"resume: {len(paths)} checkpoints for {len(seeds)} seeds")
    return paths


def pick_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise TrainError(f"device {device!r}: CUDA is not available here (use cpu or auto)")
    return device


def validate(name: str, dataset: Dataset, config: dict) -> dict:
    """The full config for ``name`` on ``dataset``, or a TrainError saying why not."""
    cls = algorithm_class(name)
    full = {**ALGORITHMS[name][1], **(config or {})}
    try:
        cls.Config.from_dict(full)
    except (TypeError, ValueError) as exc:
        raise TrainError(f"{name} config: {exc}") from None
    labels = dataset.labels()
    where = f"dataset {dataset.path}"
    if len(dataset) == 0:
        raise TrainError(f"{where}: no transitions")
    if name in NEEDS_EXPERT and "expert" not in labels:
        raise TrainError(f"{where}: {name} needs episodes labelled expert and has none "
                         f"(labels: {sorted(set(labels))}); label them in the bag's episode START events")
    if name in NEEDS_UNLABELLED and "unlabelled" not in labels:
        raise TrainError(f"{where}: {name} needs unlabelled episodes besides the expert ones, and has none")
    return full


def label_warnings(algorithm: str, dataset_path: str | Path, config: dict | None = None) -> list[str]:
    """What to tell the user about the expert labels before ``algorithm`` trains on them
    (nothing is refused; a dataset that does not load gets its error from ``train``):
    episodes labelled expert that ended terminated with less return than the median of
    those that ran their time (on a locomotion task, demonstrations that fell). BC-expert
    and DWBC imitate them like the rest (unless ``exclude_failed``), and a seed may learn the fall."""
    if algorithm not in NEEDS_EXPERT or (config or {}).get("exclude_failed"):
        return []
    try:
        dataset = Dataset.load(dataset_path)
    except DatasetError:
        return []
    episodes = dataset.episodes
    experts = np.array([i for i, e in enumerate(episodes) if e.label == "expert"], dtype=np.int64)
    returns, terminated = returns_and_terminations(episodes)
    fell = [episodes[i] for i in failed_episodes(returns, terminated, experts)]
    if not fell:
        return []
    median = completed_median(returns, terminated, experts)
    listed = ", ".join(f"{e.index} (return {e.episode_return:.1f} after {e.length} steps)" for e in fell)
    return [f"dataset {dataset.path}: {len(fell)} of {len(experts)} episodes labelled expert ended terminated with "
            f"less return than the median {median:.1f} of those that ran their time: episode(s) {listed}. "
            f"{algorithm} imitates them like the others; if they failed, label only the demonstrations to repeat, "
            f"or leave them out with -p config.exclude_failed:=true"]


def train(dataset_path: str | Path, algorithm: str, output: str | Path, config: dict | None = None, seed: int = 0,
          device: str = "cpu", resume: str | Path | Sequence[str | Path] | None = None,
          progress: Callable[[dict], None] | None = None, should_stop: Callable[[], bool] = lambda: False,
          policy_id: str | None = None, seeds: Sequence[int] | None = None,
          holdout: Sequence[int] | None = None, checkpoint_every: int = 0) -> dict[str, Any]:
    """Run a job; returns {"finished", "checkpoint", "metrics"} of the first seed, and
    "seeds", "checkpoints" and "member_metrics" of every seed. ``holdout``: episodes
    (indices into the dataset's episode table) training never sees, kept back for
    ``rank`` to score policies on; the checkpoints name them. ``checkpoint_every``:
    steps between periodic resumable checkpoints (0: none)."""
    if int(checkpoint_every) < 0:
        raise TrainError(f"checkpoint_every must be >= 0 steps (0: no periodic checkpoints), got {checkpoint_every}")
    seeds = [int(s) for s in (seeds if seeds else [seed])]
    if len(set(seeds)) != len(seeds):
        raise TrainError(f"seeds {seeds}: each seed once")
    try:
        dataset = Dataset.load(dataset_path).holding_out(holdout or [])
    except DatasetError as exc:
        raise TrainError(str(exc)) from None
    full = validate(algorithm, dataset, config or {})
    cls = algorithm_class(algorithm)
    algo = cls(dataset, full, device=pick_device(device), seeds=seeds)
    resume_paths = _resume_paths(resume, seeds, output)
    if resume_paths:
        try:
            states = [Checkpoint.load(p) for p in resume_paths]
            for ck in states:
                if ck.holdout_episodes != dataset.holdout_episodes():
                    raise ValueError(f"{ck.path} held out episodes {ck.holdout_episodes}, this run "
                                     f"{dataset.holdout_episodes()}; resume with the same holdout")
            algo.load_state_dicts([ck.resume_state() for ck in states])
        except (CheckpointError, ValueError, KeyError) as exc:
            raise TrainError(f"cannot resume from {', '.join(map(str, resume_paths))}: {exc}") from None

    def save(per_seed: list[dict], finished: bool) -> list[str]:
        paths = []
        for k, s in enumerate(seeds):
            out = seed_output(output, s, seeds)
            pid = None if policy_id is None else (policy_id if len(seeds) == 1 else f"{policy_id}-seed{s}")
            metrics = {**per_seed[k], "seeds_in_run": len(seeds)}
            try:
                if finished:
                    paths.append(str(save_checkpoint(out, algo.member(k), dataset, metrics, policy_id=pid,
                                                     name=algorithm)))
                    resumable_path(out).unlink(missing_ok=True)
                else:
                    paths.append(str(save_checkpoint(resumable_path(out), algo.member(k), dataset, metrics,
                                                     resumable=True, policy_id=pid, name=algorithm)))
            except CheckpointError as exc:  # a full disk, a read-only folder: the job fails, nothing half-written
                raise TrainError(str(exc)) from None
        return paths

    # Periodic checkpoints: pause the run every checkpoint_every steps, save, continue. The algorithms keep
    # all their state in the instance, so a paused and continued run computes what one run does.
    period = int(checkpoint_every)
    next_save = algo.states[0]["step"] + period
    while True:
        step_before = algo.states[0]["step"]
        result = algo.run(progress, lambda: should_stop() or (period > 0 and algo.states[0]["step"] >= next_save))
        per_seed = result.get("members", [result])
        finished = all(st.get("done") for st in algo.states)
        if finished or should_stop() or period == 0 or algo.states[0]["step"] == step_before:
            break
        save(per_seed, finished=False)
        next_save = algo.states[0]["step"] + period
    paths = save(per_seed, finished)
    return {"finished": finished, "checkpoint": paths[0], "metrics": per_seed[0], "seeds": seeds,
            "checkpoints": paths, "member_metrics": per_seed}


def train_remotely(job: dict, channel) -> dict[str, Any]:
    """``train(**job)`` as a task on a cluster (``oil_nodes.compute``): progress goes to
    ``channel`` (a compute channel actor) and its stop request stops the run, which then writes
    its resumable checkpoint as a stopped local job does. Paths are the cluster's: on a shared
    file system, or on the node that runs it."""
    import time

    import ray

    last = {"at": 0.0, "stop": False}

    def should_stop() -> bool:  # asked every step: the channel only every half second
        if not last["stop"] and time.monotonic() - last["at"] > 0.5:
            last["at"] = time.monotonic()
            last["stop"] = bool(ray.get(channel.stopped.remote()))
        return last["stop"]

    return train(**job, progress=lambda p: channel.put.remote(p), should_stop=should_stop)
