"""The locomotion corpora's compositions, snapshot choice and actors (no rollouts of any length)."""

import numpy as np
import pytest

from conftest import REPO
from oil_nodes.sim.paper_corpora import (
    CORPORA,
    DE_SIZES,
    LEARNER,
    Pools,
    Take,
    choose_snapshots,
    compositions,
    make_actor,
    medium_replay_length,
)
from oil_nodes.sim.tasks import make_task
from oil_nodes.spec import TaskSpec


def test_the_compositions_are_the_papers():
    comp = compositions(transitions=5000)
    assert set(comp) == set(CORPORA)
    assert comp["final"] == (Take("recorded", episodes=-1),)
    assert comp["final_snapshots"] == (Take("history", episodes=-1),)
    for other in ("random", "medium"):
        for k in DE_SIZES:  # DWBC Setting 1: 10 expert, the first k labelled, plus 1000 others
            assert comp[f"expert_{other}_{k}"] == (Take("expert", 10, labelled=k), Take(other, 1000))
        assert comp[other] == (Take(other, 1000, 5000),)
    assert comp["medium_expert"] == (Take("medium", 1000, 5000), Take("expert", 0, 5000))
    assert comp["medium_replay"] == (Take("medium_replay", episodes=-1),)


def test_medium_replay_ends_where_the_history_first_acts_at_the_medium_level():
    returns = [0.0] * 10 + [10.0, 30.0, 50.0, 70.0] + [0.0] * 5  # windows of 3: 30 (11-13), 50 (12-14), ...
    assert medium_replay_length(returns, 49.9, window=3) == 14  # the window of episodes 11..13 reaches 50
    assert medium_replay_length(returns, 29.9, window=3) == 13
    with pytest.raises(ValueError, match=r"never reaches the medium level 60.0: its best mean over 3 episodes is 50.0"):
        medium_replay_length(returns, 60.0, window=3)


def test_a_take_wants_episodes_until_both_counts_are_reached():
    t = Take("random", episodes=3, transitions=100)
    assert t.wants(0, 0, None) and t.wants(3, 99, None) and t.wants(2, 500, None)
    assert not t.wants(3, 100, None)
    whole = Take("history", episodes=-1)
    assert whole.wants(4, 10**9, 5) and not whole.wants(5, 0, 5)


def test_the_medium_snapshot_is_the_one_before_the_expert_nearest_a_third_of_its_return():
    row = {"task": "t", "expert": {"index": 5, "return": 3000.0},
           "snapshots": [{"index": i, "return": r} for i, r in enumerate([1000, 400, 900, 1200, 2000, 3100, 980])]}
    # 900 beats 1200; neither the untrained policy (1000: standing still) nor the 980 after the expert is a candidate
    assert choose_snapshots(row) == {"expert": 5, "medium": 2}
    with pytest.raises(ValueError, match="no snapshot before the expert"):
        choose_snapshots({"task": "t", "expert": {"index": 0, "return": 1.0}, "snapshots": [{"index": 0, "return": 1.0}]})


def test_pools_seed_every_episode_apart_and_name_the_committed_snapshots():
    import json

    scores = json.loads((REPO / "benchmarks/results/learners.json").read_text())
    pools = Pools("hopper", REPO / "learners", scores[LEARNER["hopper"]])
    seeds = [pools.episode(p, i).seed for p in ("expert", "medium", "random") for i in range(1000)]
    seeds += [e.seed for e in pools.history]
    assert len(set(seeds)) == len(seeds) and min(seeds) >= 1020  # apart from the evaluation seeds
    for pool in ("expert", "medium"):
        level = pools.episode(pool, 0).level
        assert level.startswith("snapshot:hopper_sac/") and (REPO / "learners" / level.partition(":")[2]).is_file()
    assert pools.episode("random", 7).level == "random"


def test_actors_act_by_the_episode_seed():
    spec = TaskSpec.load(REPO / "src/oil_nodes/config/hopper.yaml")
    task = make_task("hopper")
    task.reset(3)
    obs = task.observation()
    for level in ("random", "snapshot:hopper_sac/snapshot_0001.safetensors"):
        a, b = (make_actor("hopper", level, spec, snapshots=REPO / "learners") for _ in range(2))
        a.reset(11), b.reset(11)
        first = [a.act(obs) for _ in range(3)]
        assert all(np.array_equal(x, b.act(obs)) for x in first)
        assert not np.array_equal(first[0], first[1])  # sampled, not the mean
        assert all(np.all(np.abs(x) <= 1.0) for x in first)
    with pytest.raises(ValueError, match="no snapshots directory"):
        make_actor("hopper", "snapshot:hopper_sac/snapshot_0001.safetensors", spec)


def test_the_final_corpus_is_the_recorded_history_replayed_to_the_learners_own_returns(tmp_path):
    """A recorded history (made here as a recording learner makes it: gymnasium's env reset
    with the episode's seed, float16 actions) written as the ``final`` bag: every episode in
    order with its seed, and its return the recorded one exactly; a history whose replay
    drifts is refused by episode."""
    import gymnasium as gym

    from oil_nodes.nodes.corpora import replayed_exactly, write_task_corpora
    from oil_nodes.sim.learning_history import SEED0, RecordedEpisode, chunk_path, write_chunk

    snapshots = tmp_path / "learners"
    snapshots.mkdir()
    (snapshots / "hopper_sac").symlink_to(REPO / "learners" / "hopper_sac")
    env, rng, episodes = gym.make("Hopper-v5"), np.random.default_rng(0), []
    for i in range(4):
        env.reset(seed=SEED0 + i)
        actions, ret, done = [], 0.0, False
        while not done:
            a = rng.uniform(-1, 1, size=3).astype(np.float16)
            _, r, term, trunc, _ = env.step(a.astype(np.float64))
            actions.append(a)
            ret, done = ret + float(r), term or trunc
        episodes.append(RecordedEpisode(SEED0 + i, 0, 0, len(actions), ret, bool(term), 0.0, np.stack(actions)))
    write_chunk(chunk_path(snapshots / "hopper_history", 0), episodes[:3], 3)
    write_chunk(chunk_path(snapshots / "hopper_history", 1), episodes[3:], 3)
    import json

    scores = json.loads((REPO / "benchmarks/results/learners.json").read_text())["hopper_sac"]
    pools = Pools("hopper", snapshots, scores)
    assert pools.size("recorded") == 4
    # Random actions never act at the medium level: medium_replay says so, with the figures.
    with pytest.raises(ValueError, match=r"hopper_history: medium_replay: the recorded history \(4 episodes\) never "
                                         r"reaches the medium level 769.5"):
        pools.size("medium_replay")
    manifest = write_task_corpora("hopper", ["final"], tmp_path / "corpora", snapshots, pools, log=lambda _: None)["final"]
    assert [(e["seed"], e["steps"], e["return"]) for e in manifest["episodes"]] == \
        [(e.seed, e.length, e.episode_return) for e in episodes]
    assert replayed_exactly(pools, manifest)
    manifest["episodes"][2]["return"] += 0.5
    with pytest.raises(ValueError, match=r"hopper_history's history drifted from it \(episodes \[2\] of 4"):
        replayed_exactly(pools, manifest)


def test_without_a_recorded_history_final_says_how_to_record_one(tmp_path):
    import json

    (tmp_path / "hopper_sac").symlink_to(REPO / "learners" / "hopper_sac")
    scores = json.loads((REPO / "benchmarks/results/learners.json").read_text())["hopper_sac"]
    with pytest.raises(FileNotFoundError, match=r"benchmarks/learners.py hopper_history` records it"):
        Pools("hopper", tmp_path, scores).size("recorded")
