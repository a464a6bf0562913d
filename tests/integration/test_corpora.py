"""The corpus writer writes what `collect` records over DDS, and `corpora` is deterministic."""

import json
import subprocess
import sys

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from conftest import CONFIG, REPO
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest
from oil_nodes.nodes.collect import collect
from oil_nodes.nodes.corpora import write_bag
from oil_nodes.sim.corpora import PlannedEpisode

LEARNERS = REPO / "learners"
ARRAYS = ("observations", "actions", "rewards", "terminals", "timeouts", "stale", "timestamps")

# A few short episodes per task: snapshots (sampled actions, so the noise must follow
# the seed on both paths), a random one, labels of both kinds. The ant covers the
# floating base (nav_msgs/Odometry, geometry_msgs/TwistStamped).
PLANS = {
    "hopper": [PlannedEpisode(31, "snapshot:hopper_sac/snapshot_0001.safetensors", "expert"),
               PlannedEpisode(32, "random", "unlabelled"),
               PlannedEpisode(33, "snapshot:hopper_sac/snapshot_0002.safetensors", "unlabelled")],
    "ant": [PlannedEpisode(41, "random", "expert"),
            PlannedEpisode(42, "snapshot:ant/snapshot_0003.safetensors", "unlabelled")],
}


def connections(bag):
    with Reader(bag) as reader:
        return {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}


@pytest.mark.parametrize("task", sorted(PLANS))
def test_a_corpus_written_directly_ingests_like_one_recorded_over_dds(task, tmp_path, ros_domain):
    plan = PLANS[task]
    recorded = collect(task, plan, tmp_path / "dds", "c", storages=("mcap",), log=lambda _: None,
                       snapshots=LEARNERS)
    written = write_bag(task, plan, tmp_path / "direct", "c", LEARNERS)
    # Same episodes, steps and returns, seed by seed.
    strip = lambda rows: [{k: r[k] for k in ("episode", "seed", "level", "label", "steps", "return", "outcome")}  # noqa: E731
                          for r in rows]
    assert strip(written["episodes"]) == strip(recorded["episodes"])
    # Same topics and types; as many messages, but for states the simulator sent again over DDS.
    dds, direct = connections(tmp_path / "dds" / "c_mcap"), connections(tmp_path / "direct" / "c_mcap")
    assert {t: m for t, (m, _) in dds.items()} == {t: m for t, (m, _) in direct.items()}
    spec_obs = {"/joint_states", "/odom", "/torso/velocity"}
    for topic, (_, n) in direct.items():
        assert dds[topic][1] == n or (topic in spec_obs and dds[topic][1] > n), (topic, dds[topic][1], n)
    for name in ("dds", "direct"):
        ingest([tmp_path / name / "c_mcap"], CONFIG / f"{task}.yaml", tmp_path / f"{name}.oilds")
    a, b = Dataset.load(tmp_path / "dds.oilds"), Dataset.load(tmp_path / "direct.oilds")
    for field in ARRAYS:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert a.sha256 == b.sha256
    assert [(e["label"], e["seed"], e["length"]) for e in a.meta["episodes"]] == \
        [(e["label"], e["seed"], e["length"]) for e in b.meta["episodes"]]
    assert len(a) == sum(r["steps"] for r in written["episodes"])


def test_corpora_command_is_deterministic_and_reports(tmp_path):
    """Two runs of a small hopper corpus give the same datasets; corpora.json has its figures."""
    scores = tmp_path / "learners.json"
    learners = json.loads((REPO / "benchmarks/results/learners.json").read_text())
    scores.write_text(json.dumps({"hopper_sac": learners["hopper_sac"]}))
    figures = []
    for run in ("one", "two"):
        results = tmp_path / f"{run}.json"
        done = subprocess.run(
            [sys.executable, "-m", "oil_nodes.nodes.corpora", "--task", "hopper", "--corpus", "expert_random_4",
             "--corpus", "random", "--transitions", "3000", "--out", str(tmp_path / run), "--snapshots", str(LEARNERS),
             "--scores", str(scores), "--results", str(results), "--jobs", "1"],
            capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
        figures.append(json.loads(results.read_text())["tasks"]["hopper"])
    one, two = figures
    assert one["corpora"] == two["corpora"]  # the datasets' sha256 among them
    er, rnd = one["corpora"]["expert_random_4"], one["corpora"]["random"]
    assert er["episodes"] == 10 + 1000 and er["labelled_expert_episodes"] == 4
    assert rnd["episodes"] >= 1000 and rnd["transitions"] >= 3000 and rnd["labelled_expert_episodes"] == 0
    # The two share the random pool's first 1000 episodes: the same seeds, the same returns.
    m_er = json.loads((tmp_path / "one" / "hopper_expert_random_4.json").read_text())["episodes"]
    m_rnd = json.loads((tmp_path / "one" / "hopper_random.json").read_text())["episodes"]
    assert [(e["seed"], e["return"]) for e in m_er[10:]] == [(e["seed"], e["return"]) for e in m_rnd[:1000]]
    assert er["behaviour_return"]["best_1pct_mean"] > 10 * rnd["behaviour_return"]["best_1pct_mean"]
    assert one["snapshots_used"]["expert"] > one["snapshots_used"]["medium"]
