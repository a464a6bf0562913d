"""Minari export and import (oil_nodes.interop): the bundled reacher corpus exported, read back with
``minari.load_dataset`` (in the interop venv), every array compared, and imported again; bad input."""

import subprocess
import sys

import numpy as np
import pytest

from conftest import CONFIG
from interop_helpers import python, reacher, read_back  # noqa: F401 (fixtures)
from oil_nodes.dataset import Dataset
from oil_nodes.interop import InteropError, export_dataset, import_dataset, observation_bounds
from oil_nodes.spec import TaskSpec


def test_reacher_to_minari_and_back(python, reacher, tmp_path):
    a = reacher
    out = export_dataset(a.path, "minari", tmp_path / "minari")
    assert [p.name for p in out.iterdir()] == ["reacher-v0"]  # only under the output root, never ~/.minari
    got, info = read_back(python, tmp_path, "minari", out, "reacher-v0")
    assert (info["total_episodes"], info["total_steps"]) == (30, 1500)
    np.testing.assert_array_equal(got["lengths"], [e.length for e in a.episodes])
    for mine, theirs in (("observations", "observations"), ("actions", "actions"), ("rewards", "rewards"),
                         ("terminals", "terminations"), ("timeouts", "truncations")):
        np.testing.assert_array_equal(got[theirs], getattr(a, mine))  # float64 kept: exact
    np.testing.assert_array_equal(got["final"], a.observations[[e.stop - 1 for e in a.episodes]])
    np.testing.assert_array_equal(got["act_low"], a.spec.action.low)
    np.testing.assert_array_equal(got["act_high"], a.spec.action.high)
    assert np.isinf(got["obs_low"]).all() and np.isinf(got["obs_high"]).all()  # reacher clips nothing
    assert [o["label"] for o in info["options"]] == a.labels()
    np.testing.assert_array_equal(got["seeds"], [e.seed for e in a.episodes])

    b = import_dataset(out, "minari", CONFIG / "reacher.yaml", tmp_path / "back.oilds")
    for name in ("observations", "actions", "rewards", "terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
    assert b.labels() == a.labels() and [e.outcome for e in b.episodes] == [e.outcome for e in a.episodes]
    np.testing.assert_array_equal(b.returns(), a.returns())
    # Import then export: the same arrays as the source's.
    again, _ = read_back(python, tmp_path, "minari", export_dataset(b.path, "minari", tmp_path / "again"),
                         "reacher-v0")
    for key, value in got.items():
        np.testing.assert_array_equal(again[key], value, err_msg=key)
    # Labels from a list of expert episodes instead, through the command.
    cmd = [sys.executable, "-m", "oil_nodes.nodes.dataset_import", str(out), "--format", "minari", "--task",
           "reacher", "-o", str(tmp_path / "listed.oilds"), "--expert-episodes", "0,3,5"]
    run = subprocess.run(cmd, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    labels = Dataset.load(tmp_path / "listed.oilds").labels()
    assert [i for i, lab in enumerate(labels) if lab == "expert"] == [0, 3, 5]


def test_bad_input_is_named_and_leaves_nothing(python, reacher, tmp_path, monkeypatch):
    out = export_dataset(reacher.path, "minari", tmp_path / "minari")
    with pytest.raises(InteropError, match=r"minari source .*minari: observation names "
                                          r"\['/joint_states/position/joint0'.*spec inverted_double_pendulum's are"):
        import_dataset(out, "minari", CONFIG / "inverted_double_pendulum.yaml", tmp_path / "x.oilds")
    with pytest.raises(InteropError, match=r"expert episodes \[30\] do not exist \(it has 30"):
        import_dataset(out, "minari", CONFIG / "reacher.yaml", tmp_path / "x.oilds", expert_episodes=[1, 30])
    assert not (tmp_path / "x.oilds").exists() and not list(tmp_path.glob(".x.oilds*"))
    with pytest.raises(InteropError, match="format 'rlds': one of lerobot, minari"):
        export_dataset(reacher.path, "rlds", tmp_path / "y")
    with pytest.raises(InteropError, match=r"lerobot source .*missing does not exist"):
        import_dataset(tmp_path / "missing", "lerobot", CONFIG / "reacher.yaml", tmp_path / "x.oilds")
    monkeypatch.setenv("OIL_INTEROP_PYTHON", str(tmp_path / "nowhere" / "python"))
    with pytest.raises(InteropError, match=r"nowhere/python does not exist: build it with `make setup-interop`"):
        export_dataset(reacher.path, "lerobot", tmp_path / "z")
    assert not (tmp_path / "z").exists() and not list(tmp_path.glob(".z*"))


def test_observation_bounds_are_the_specs_clip_limits():
    spec = TaskSpec.load(CONFIG / "hopper.yaml")  # velocities clipped to +-10, positions free
    lo, hi = observation_bounds(spec)
    velocity = np.array(["/velocity/" in n for n in spec.observation_names()])
    assert velocity.sum() == 6 and len(lo) == spec.obs_dim == 11
    np.testing.assert_array_equal(lo[velocity], -10.0)
    np.testing.assert_array_equal(hi[velocity], 10.0)
    assert np.isinf(lo[~velocity]).all() and np.isinf(hi[~velocity]).all()
