"""Checkpoints: self-describing, atomic, and never executing code when loaded."""

import dataclasses
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from conftest import CONFIG, REPO
from oil_nodes.checkpoint import Checkpoint, CheckpointError, save_checkpoint
from oil_nodes.dataset import ARRAYS, Dataset, write_dataset
from oil_nodes.ingest import ingest
from oil_nodes.learn.bc import BC
from oil_nodes.learn.policy import make_act_fn
from oil_nodes.train import TrainError, label_warnings, resumable_path, train


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("ds") / "reacher_mixed.oilds"
    ingest([REPO / "bags" / "reacher_mixed_mcap"], CONFIG / "reacher.yaml", path)
    return Dataset.load(path)


def test_round_trip_acts_like_the_trained_policy(tmp_path, dataset):
    algo = BC(dataset, {"steps": 50}, seed=3)
    algo.run()
    path = save_checkpoint(tmp_path / "bc.safetensors", algo, dataset, {"note": 1.0})
    ck = Checkpoint.load(path)
    assert ck.algorithm == "bc" and ck.spec == dataset.spec and ck.metrics == {"note": 1.0}
    assert ck.meta["dataset"]["sha256"] == dataset.sha256 and not ck.resumable
    obs = dataset.observations[:20]
    expected = np.array([make_act_fn(algo.policy, algo.normalizer, algo.scaler)(o) for o in obs])
    np.testing.assert_allclose(ck.act_batch(obs), expected, atol=1e-6)
    acts = ck.act_batch(obs * 100)  # far outside the data: still within the limits
    assert np.all(acts >= np.array(dataset.spec.action.low)) and np.all(acts <= np.array(dataset.spec.action.high))
    assert ck.log_prob(obs, dataset.actions[:20]).shape == (20,)
    assert [p.name for p in tmp_path.iterdir()] == ["bc.safetensors"]  # no temporary left


def test_loading_never_runs_code_from_the_file(tmp_path):
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    for name, write in (("pickled.safetensors", lambda p: p.write_bytes(pickle.dumps(Payload()))),
                        ("torch_save.pt", lambda p: torch.save({"x": Payload()}, p))):
        path = tmp_path / name
        write(path)
        marker.unlink(missing_ok=True)
        with pytest.raises(CheckpointError, match="not a safetensors file"):
            Checkpoint.load(path)
        assert not marker.exists(), f"loading {name} executed code"


def test_bad_checkpoints_are_refused_by_name(tmp_path, dataset):
    save_file({"x": torch.zeros(1)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(CheckpointError, match="no oil metadata"):
        Checkpoint.load(tmp_path / "plain.safetensors")
    algo = BC(dataset, {"steps": 1})
    path = save_checkpoint(tmp_path / "ok.safetensors", algo, dataset)
    from safetensors import safe_open
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads(f.metadata()["oil"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    meta["version"] = 99
    save_file(tensors, str(tmp_path / "v99.safetensors"), metadata={"oil": json.dumps(meta)})
    with pytest.raises(CheckpointError, match="version 99"):
        Checkpoint.load(tmp_path / "v99.safetensors")
    meta["version"] = 1
    tensors["policy.mu.weight"] = torch.zeros(3, 3)
    save_file(tensors, str(tmp_path / "shape.safetensors"), metadata={"oil": json.dumps(meta)})
    with pytest.raises(CheckpointError, match="weights do not fit"):
        Checkpoint.load(tmp_path / "shape.safetensors")


def test_stopped_job_resumes_to_the_same_weights(tmp_path, dataset):
    config = {"steps": 120, "log_every": 10}
    whole = train(dataset.path, "bc", tmp_path / "whole.safetensors", config, seed=5)
    assert whole["finished"]
    seen = []
    part = train(dataset.path, "bc", tmp_path / "part.safetensors", config, seed=5,
                 progress=seen.append, should_stop=lambda: bool(seen) and seen[-1]["step"] >= 40)
    assert not part["finished"] and part["checkpoint"] == str(resumable_path(tmp_path / "part.safetensors"))
    assert Checkpoint.load(part["checkpoint"]).resumable
    done = train(dataset.path, "bc", tmp_path / "part.safetensors", config, seed=5, resume=part["checkpoint"])
    assert done["finished"] and not resumable_path(tmp_path / "part.safetensors").exists()
    a = Checkpoint.load(whole["checkpoint"]).policy.state_dict()
    b = Checkpoint.load(done["checkpoint"]).policy.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_validation_comes_first(tmp_path, dataset):
    history = tmp_path / "history.oilds"
    ingest([REPO / "bags" / "reacher_history_mcap"], CONFIG / "reacher.yaml", history)
    with pytest.raises(TrainError, match="bc_expert needs episodes labelled expert and has none"):
        train(history, "bc_expert", tmp_path / "x.safetensors")
    with pytest.raises(TrainError, match="unknown option"):
        train(dataset.path, "bc", tmp_path / "x.safetensors", {"stepz": 3})
    with pytest.raises(TrainError, match="algorithm 'gail' is not one of"):
        train(dataset.path, "gail", tmp_path / "x.safetensors")
    assert not (tmp_path / "x.safetensors").exists()


def test_expert_labelled_episodes_that_failed_are_named_before_training(tmp_path, dataset):
    """An episode labelled expert that ended terminated with less return than the median of
    those that ran their time (a locomotion demonstration that fell) is named; one that ended
    early with more (a task done) is not, and algorithms that ignore the labels hear nothing."""
    assert label_warnings("dwbc", dataset.path) == []  # the reacher's episodes all run their time
    experts = sorted((e for e in dataset.episodes if e.label == "expert"), key=lambda e: e.episode_return)
    arrays = {name: np.asarray(getattr(dataset, name)) for name in ARRAYS}

    def ended(index: int) -> Path:  # the dataset with episode ``index`` marked terminated
        episodes = [dataclasses.replace(e, outcome="terminated") if e.index == index else e for e in dataset.episodes]
        return write_dataset(tmp_path / f"ended_{index}.oilds", dataset.spec, arrays, episodes)

    fell = ended(experts[0].index)
    (warning,) = label_warnings("bc_expert", fell)
    assert f"dataset {fell}: 1 of {len(experts)} episodes labelled expert ended terminated" in warning
    assert f"episode(s) {experts[0].index} (return {experts[0].episode_return:.1f} after {experts[0].length} steps)" in warning
    assert label_warnings("bc", fell) == [] and label_warnings("coil", fell) == []
    assert label_warnings("dwbc", ended(experts[-1].index)) == []
    assert label_warnings("dwbc", tmp_path / "missing.oilds") == []  # train() gives that error


def test_a_batched_job_writes_one_ordinary_checkpoint_per_seed(tmp_path, dataset):
    config = {"steps": 60, "log_every": 10, "d_update_every": 5}
    seen = []
    part = train(dataset.path, "dwbc", tmp_path / "dwbc.safetensors", config, seeds=[4, 1], progress=seen.append,
                 should_stop=lambda: bool(seen) and seen[-1]["step"] >= 20)
    assert not part["finished"] and part["checkpoints"] == [
        str(resumable_path(tmp_path / f"dwbc.seed{s}.safetensors")) for s in (4, 1)]
    assert seen[-1]["seeds"] == [4, 1] and len(seen[-1]["member_losses"]) == 2
    done = train(dataset.path, "dwbc", tmp_path / "dwbc.safetensors", config, seeds=[4, 1],
                 resume=tmp_path / "dwbc.seed{seed}.resume.safetensors")
    assert done["finished"] and done["checkpoints"] == [str(tmp_path / f"dwbc.seed{s}.safetensors") for s in (4, 1)]
    single = train(dataset.path, "dwbc", tmp_path / "single.safetensors", config, seed=1)
    a, b = Checkpoint.load(done["checkpoints"][1]), Checkpoint.load(single["checkpoint"])  # each loads alone
    assert a.meta["seed"] == 1 and not a.resumable and a.discriminator_tensors()
    obs = dataset.observations[:50]
    np.testing.assert_allclose(a.act_batch(obs), b.act_batch(obs), rtol=1e-6, atol=1e-6)
    assert not np.allclose(Checkpoint.load(done["checkpoints"][0]).act_batch(obs), a.act_batch(obs))
    assert not any(p.name.endswith(".resume.safetensors") for p in tmp_path.iterdir())
