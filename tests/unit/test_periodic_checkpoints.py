"""Periodic resumable checkpoints (train(checkpoint_every=N)): writing them
changes nothing in what a run computes, and a run resumed from any of them
ends bit for bit as the undisturbed run (the killed-process case is in
tests/integration/test_kills.py)."""

import shutil

import pytest
import torch

from conftest import CONFIG, REPO
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.ingest import ingest
from oil_nodes.train import TrainError, resumable_path, train

CASES = {
    "bc": {"steps": 40, "hidden": [16, 16], "batch_size": 32},
    "coil": {"num_trajectories": 2, "loops_per_trajectory": 4, "pretrain_steps": 5, "hidden": [16],
             "batch_size": 32, "alpha": 0.3, "fixed_std": 1.0},
    "dwbc": {"steps": 30, "d_update_every": 7, "hidden": [16], "batch_size": 32},
    "bcnd": {"members": 2, "iterations": 2, "steps_per_iteration": 8, "hidden": [8], "batch_size": 16},
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("ds") / "reacher_mixed.oilds"
    ingest([REPO / "bags" / "reacher_mixed_mcap"], CONFIG / "reacher.yaml", path)
    return path


def same(a: Checkpoint, b: Checkpoint) -> bool:
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.parametrize("algorithm", list(CASES))
def test_periodic_checkpoints_change_nothing_and_each_resumes_to_the_same_end(tmp_path, dataset, algorithm):
    config = CASES[algorithm]
    whole = Checkpoint.load(train(dataset, algorithm, tmp_path / "whole.safetensors", config, seed=1)["checkpoint"])
    out = tmp_path / "p.safetensors"
    snapshots = []  # every periodic checkpoint, as a killed job could have left it

    def keep(_progress):
        if resumable_path(out).is_file() and (not snapshots or snapshots[-1][1] != resumable_path(out).stat().st_mtime_ns):
            copy = tmp_path / f"snap{len(snapshots)}.resume.safetensors"
            shutil.copy(resumable_path(out), copy)
            snapshots.append((copy, resumable_path(out).stat().st_mtime_ns))

    result = train(dataset, algorithm, out, {**config, "log_every": 1}, seed=1, checkpoint_every=7, progress=keep)
    assert result["finished"] and not resumable_path(out).exists()
    assert same(Checkpoint.load(out), whole)
    assert len(snapshots) >= 2
    for k, (snap, _) in enumerate(snapshots):
        steps = Checkpoint.load(snap).metrics["steps"]
        assert 0 < steps < whole.metrics["steps"]
        resumed = train(dataset, algorithm, tmp_path / f"r{k}.safetensors", config, seed=1, resume=snap)
        assert resumed["finished"] and same(Checkpoint.load(resumed["checkpoint"]), whole), f"from step {steps}"


def test_resume_auto_starts_afresh_without_a_resumable_checkpoint(tmp_path, dataset):
    out = tmp_path / "bc.safetensors"
    assert train(dataset, "bc", out, CASES["bc"], resume="auto", checkpoint_every=10)["finished"]
    with pytest.raises(TrainError, match="checkpoint_every"):
        train(dataset, "bc", out, CASES["bc"], checkpoint_every=-1)
