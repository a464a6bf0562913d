"""CommandGuard: every cycle ends in a command within the limits, the safe command, or nothing."""

import dataclasses

import numpy as np
import pytest
import torch

from conftest import CONFIG, REPO
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.ingest import ingest
from oil_nodes.observe import Observation
from oil_nodes.serving import INVALID, MISSING, ActionComparison, CommandGuard, PolicyMismatch, zero_command
from oil_nodes.spec import TaskSpec
from oil_nodes.train import train

NOW = 10_000_000_000


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    work = tmp_path_factory.mktemp("serving")
    out = {}
    for task in ("reacher", "inverted_double_pendulum"):
        ingest([REPO / "bags" / f"{task}_mixed_mcap"], CONFIG / f"{task}.yaml", work / f"{task}.oilds")
        out[task] = train(work / f"{task}.oilds", "bc", work / f"{task}.safetensors", {"steps": 50})["checkpoint"]
    return out


def obs(vector, stamp=NOW):
    return Observation(np.asarray(vector, dtype=np.float64), stamp)


def test_actions_stay_within_the_limits_and_problems_fall_back(checkpoints):
    ck = Checkpoint.load(checkpoints["reacher"])
    guard = CommandGuard(ck.spec, ck, "hold", stale_periods=3)
    assert guard.decide(obs(np.zeros(5)), NOW).status == "no_command"  # wrong size, nothing to hold yet
    ok = guard.decide(obs([1e9, -1e9, 1e9, -1e9, 5.0, 5.0]), NOW)
    assert ok.status == "ok" and np.all(np.abs(ok.command) <= 1.0)
    nan = guard.decide(obs([np.nan, 0, 0, 0, 0, 0]), NOW)
    assert nan.status == "safe_command" and np.array_equal(nan.command, ok.command)
    assert "/joint_states/position/joint0" in nan.reason
    stale = guard.decide(obs(np.zeros(6), stamp=NOW - 70_000_000), NOW)  # 3 periods of 20 ms = 60 ms
    assert stale.status == "safe_command" and "old" in stale.reason
    assert "use_sim_time" in guard.decide(obs(np.zeros(6), stamp=0), 10**13).reason  # hours apart
    guard.decide(None, NOW, "no message yet on /target", MISSING)
    c = guard.counters
    assert (c.commands_published, c.safe_commands, c.invalid_observations, c.stale_observations,
            c.missing_topics, c.no_commands) == (1, 4, 2, 2, 1, 1)
    zero = CommandGuard(ck.spec, ck, "zero").decide(None, NOW, "bad", INVALID)
    assert zero.command.tolist() == [0.0, 0.0]
    assert CommandGuard(ck.spec, ck, "none").decide(None, NOW, "bad", INVALID).command is None


def test_a_policy_that_returns_nan_never_reaches_the_robot(checkpoints):
    ck = Checkpoint.load(checkpoints["reacher"])
    with torch.no_grad():
        for p in ck.policy.parameters():
            p.fill_(float("nan"))
    d = CommandGuard(ck.spec, ck, "zero").decide(obs(np.zeros(6)), NOW)
    assert d.status == "safe_command" and "non-finite" in d.reason and d.command.tolist() == [0.0, 0.0]


def test_zero_outside_the_limits_becomes_the_nearest_limit():
    spec = TaskSpec.load(CONFIG / "reacher.yaml")
    action = dataclasses.replace(spec.action, low=(0.5, -1.0), high=(1.0, -0.25))
    assert zero_command(dataclasses.replace(spec, action=action)).tolist() == [0.5, -0.25]


def test_a_checkpoint_for_other_topics_is_refused_and_the_old_one_kept(checkpoints):
    reacher, pendulum = Checkpoint.load(checkpoints["reacher"]), Checkpoint.load(checkpoints["inverted_double_pendulum"])
    with pytest.raises(PolicyMismatch, match=r"rate_hz: 50.0 != 20.0.*observation: \["):
        CommandGuard(reacher.spec, pendulum)
    guard = CommandGuard(reacher.spec, reacher)
    with pytest.raises(PolicyMismatch, match="action"):
        guard.swap(pendulum)
    assert guard.checkpoint is reacher
    with pytest.raises(ValueError, match="safe_command"):
        CommandGuard(reacher.spec, reacher, "brake")


def test_action_comparison_per_dimension():
    cmp = ActionComparison(2)
    cmp.add([1.0, 0.0], [0.0, 0.0])
    cmp.add([0.0, 0.0], [0.0, 2.0])
    assert cmp.mean_abs.tolist() == [0.5, 1.0] and cmp.rmse.tolist() == pytest.approx([0.5 ** 0.5, 2 ** 0.5])
    assert "2 recorded commands compared" in cmp.table(["a", "b"])


def test_shadow_pairing_by_publication_time_survives_reordering_and_drops():
    """Observation k published at 10k, its recorded command at 10k + 5: each command pairs with
    the observation just before it, whatever order they arrive in."""
    cmp = ActionComparison(1)
    cmp.predicted(10, np.array([1.0]))
    cmp.recorded(15, np.array([1.0]))
    cmp.recorded(25, np.array([2.0]))  # command 2 came before observation 2 was seen
    cmp.predicted(20, np.array([2.0]))
    cmp.predicted(30, np.array([3.0]))  # pairs 15 -> 10 and 25 -> 20
    # observation 4 (published at 40) was lost: command 4 must not pair with observation 3's action
    cmp.recorded(35, np.array([3.0]))
    cmp.recorded(45, np.array([9.0]))
    cmp.predicted(50, None)  # observation 5 had no usable action
    cmp.recorded(55, np.array([9.0]))
    cmp.flush()
    assert cmp.count == 3 and cmp.mean_abs.tolist() == [0.0]


def test_synchronized_observations_match_parts_by_stamp():
    """A node that falls behind hears step 2's target before step 1's joints: step 1 is still
    answered once complete, then step 2; a copy of an answered step is not answered again."""
    from types import SimpleNamespace

    from oil_nodes.observe import ObservationAssembler
    from oil_nodes.sim.tasks import config_path
    from oil_nodes.spec import TaskSpec

    spec = TaskSpec.load(config_path("reacher"))
    stamp = lambda ns: SimpleNamespace(sec=ns // 10**9, nanosec=ns % 10**9)  # noqa: E731

    def joints(ns, q):
        return SimpleNamespace(header=SimpleNamespace(stamp=stamp(ns)), name=["joint0", "joint1"],
                               position=[q, 0.0], velocity=[0.0, 0.0], effort=[])

    def target(ns, x):
        return SimpleNamespace(header=SimpleNamespace(stamp=stamp(ns)), point=SimpleNamespace(x=x, y=0.0, z=0.0))

    a = ObservationAssembler(spec)
    assert a.add("/target", target(10, 0.1), 0) is None
    assert a.add("/target", target(20, 0.2), 0) is None  # step 2's target first
    first = a.add("/joint_states", joints(10, 1.0), 0)
    assert first.stamp_ns == 10 and first.vector.tolist() == [1.0, 0.0, 0.0, 0.0, 0.1, 0.0]
    second = a.add("/joint_states", joints(20, 2.0), 0)
    assert second.stamp_ns == 20 and second.vector.tolist() == [2.0, 0.0, 0.0, 0.0, 0.2, 0.0]
    assert a.add("/target", target(20, 0.2), 0) is None and a.add("/joint_states", joints(20, 2.0), 0) is None
    assert a.add("/joint_states", joints(10, 1.0), 0) is None  # older than what was answered
    a.emit_again()  # the answer to step 2 was lost: its resent copy is answered
    assert a.add("/target", target(20, 0.2), 0) is None and a.add("/joint_states", joints(20, 2.0), 0).stamp_ns == 20
