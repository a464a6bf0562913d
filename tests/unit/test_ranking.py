"""Ranking on held-out experts: datasets holding episodes out, training that never sees them,
the criteria (the discriminator's forms, FQE) and candidates refused for having seen them."""

import numpy as np
import pytest
import torch

from conftest import CONFIG, REPO
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.dataset import Dataset, DatasetError, statistics
from oil_nodes.fqe import fqe
from oil_nodes.ingest import ingest
from oil_nodes.learn.dwbc import Discriminator
from oil_nodes.ranking import (
    COMBINED,
    CRITERIA,
    DEFAULT_CRITERION,
    RANK_AVERAGE,
    Candidate,
    EpisodeValues,
    OfflineScorer,
    RankingError,
    add_rank_average,
    pick,
    rank,
)
from oil_nodes.train import TrainError, resumable_path, train


@pytest.fixture(scope="module")
def reacher(tmp_path_factory):
    work = tmp_path_factory.mktemp("ranking")
    path = work / "reacher_mixed.oilds"
    ingest([REPO / "bags" / "reacher_mixed_mcap"], CONFIG / "reacher.yaml", path)
    ds = Dataset.load(path)
    experts = [i for i, label in enumerate(ds.labels()) if label == "expert"]
    assert len(experts) == 2
    return work, path, ds, experts


def test_holding_out_leaves_the_episodes_out(reacher):
    _, _, ds, experts = reacher
    held = ds.holding_out([experts[1], 7])
    kept = [i for i in range(ds.num_episodes) if i not in (experts[1], 7)]
    rows = np.concatenate([np.arange(ds.episodes[i].start, ds.episodes[i].stop) for i in kept])
    assert held.holdout_episodes() == sorted([experts[1], 7]) and ds.holdout_episodes() == []
    assert len(held) == rows.size == len(ds) - ds.episodes[experts[1]].length - ds.episodes[7].length
    for name in ("observations", "actions", "rewards", "terminals"):
        np.testing.assert_array_equal(getattr(held, name), np.asarray(getattr(ds, name))[rows])
    assert [e.index for e in held.episodes] == [ds.episodes[i].index for i in kept]
    for e, i in zip(held.episodes, kept):  # rebased onto the new arrays, the same transitions
        np.testing.assert_array_equal(held.observations[e.start:e.stop], ds.episode(i).observations)
    assert held.stats == statistics(held.observations, held.actions) != ds.stats
    assert held.sha256 == ds.sha256 and ds.holding_out([]) is ds
    with pytest.raises(DatasetError, match=r"held-out episodes \[99\] do not exist"):
        ds.holding_out([99])


def test_training_never_sees_held_out_episodes(reacher):
    work, path, ds, experts = reacher
    out = train(path, "bc_expert", work / "e.safetensors", {"steps": 20}, holdout=[experts[1]])
    ck = Checkpoint.load(out["checkpoint"])
    assert ck.holdout_episodes == [experts[1]]
    # The normaliser is that of the data trained on, not of the whole dataset.
    np.testing.assert_allclose(ck.normalizer.mean, ds.holding_out([experts[1]]).stats["observations"]["mean"])
    with pytest.raises(TrainError, match="needs episodes labelled expert"):
        train(path, "bc_expert", work / "none.safetensors", {"steps": 20}, holdout=experts)
    stopped = train(path, "bc", work / "r.safetensors", {"steps": 50}, holdout=[3], should_stop=lambda: True)
    assert not stopped["finished"]
    with pytest.raises(TrainError, match="resume with the same holdout"):
        train(path, "bc", work / "r.safetensors", {"steps": 50}, holdout=[4],
              resume=resumable_path(work / "r.safetensors"))


def test_rank_scores_held_out_experts_and_refuses_candidates_that_saw_them(reacher):
    work, path, ds, experts = reacher
    held = [experts[1]]
    judge = train(path, "dwbc", work / "judge.safetensors", {"steps": 200}, holdout=held)["checkpoint"]
    fair = train(path, "bc", work / "fair.safetensors", {"steps": 100}, holdout=held)["checkpoint"]
    saw = train(path, "bc", work / "saw.safetensors", {"steps": 100})["checkpoint"]
    scorer = OfflineScorer(Checkpoint.load(judge), ds)  # the judge's holdout by default
    assert scorer.holdout == held and scorer.episodes == held
    np.testing.assert_array_equal(scorer.obs, ds.episode(experts[1]).observations)
    scores = scorer.scores(Checkpoint.load(fair))
    assert set(scores) == set(CRITERIA) and all(np.isfinite(v) for v in scores.values())
    assert 0.1 <= scores["dwbc_discriminator"] <= 0.9
    with pytest.raises(RankingError, match=rf"candidate {saw} was trained on episodes \[{experts[1]}\]"):
        scorer.scores(Checkpoint.load(saw))
    with pytest.raises(RankingError, match=r"held-out episodes \[3\] are not expert-labelled"):
        OfflineScorer(Checkpoint.load(judge), ds, holdout=[3])
    # A judge that held nothing out scores on every expert episode, as the seed does.
    open_judge = train(path, "dwbc", work / "open_judge.safetensors", {"steps": 50})["checkpoint"]
    assert OfflineScorer(Checkpoint.load(open_judge), ds).episodes == experts
    candidates, _, scored_on = rank(path, judge, [fair, judge], fqe_steps=50)
    assert [c.name for c in candidates] == ["fair", "judge"] and scored_on == held
    assert all(set(c.offline) == set(CRITERIA) | {"fqe", RANK_AVERAGE} for c in candidates)
    for c in candidates:  # the per-episode values add up to the criteria they resample
        for k in COMBINED:
            e = c.by_episode[k]
            assert len(e.counts) == ds.num_episodes
            assert e.totals.sum() / e.counts.sum() == pytest.approx(c.offline[k], rel=1e-5, abs=1e-6)
    chosen = pick(candidates)
    assert chosen.criterion == RANK_AVERAGE and 0 < chosen.confidence <= 1
    assert chosen.name == max(candidates, key=lambda c: c.offline[RANK_AVERAGE]).name
    assert chosen.confidence + sum(chosen.contenders.values()) == pytest.approx(1.0)
    without_fqe, _, _ = rank(path, judge, [fair, judge])
    assert pick(without_fqe).criterion == DEFAULT_CRITERION


def synthetic(name: str, per_episode: list[float], fqe_per_episode: list[float] | None = None) -> Candidate:
    """A candidate whose d on own actions is per_episode (one sample per episode); FQE likewise."""
    ones = np.ones(len(per_episode))
    c = Candidate(name, f"{name}.safetensors", {DEFAULT_CRITERION: float(np.mean(per_episode))},
                  by_episode={DEFAULT_CRITERION: EpisodeValues(np.array(per_episode, dtype=float), ones)})
    if fqe_per_episode is not None:
        c.offline["fqe"] = float(np.mean(fqe_per_episode))
        c.by_episode["fqe"] = EpisodeValues(np.array(fqe_per_episode, dtype=float), ones)
    return c


def test_pick_confidence_is_how_often_the_pick_stays_first_when_episodes_are_resampled():
    rng = np.random.default_rng(0)
    noise = rng.normal(size=(3, 40))
    clear = [synthetic("best", 2 + noise[0]), synthetic("worse", noise[1]), synthetic("worst", -2 + noise[2])]
    chosen = pick(clear)
    assert (chosen.name, chosen.criterion, chosen.confidence, chosen.contenders) == ("best", DEFAULT_CRITERION, 1.0, {})
    # a leads b by 0.01 on average, where episode by episode they differ by +-1: a coin toss, and the
    # pick says so (a normal approximation gives a 52 % chance that a stays first).
    swing = np.where(np.arange(40) % 2 == 0, 1.0, -1.0)
    close = [synthetic("a", noise[0] + swing + 0.01), synthetic("b", noise[0]), synthetic("c", noise[0] - 5)]
    chosen = pick(close)
    assert chosen.name == "a" and 0.35 < chosen.confidence < 0.7 and list(chosen.contenders) == ["b"]
    assert chosen.confidence + chosen.contenders["b"] == pytest.approx(1.0)
    assert "confidence" in chosen.describe() and chosen.name in chosen.describe()
    with pytest.raises(RankingError, match="no per-episode scores"):
        pick([Candidate("bare", "bare.safetensors", {DEFAULT_CRITERION: 1.0})])


def test_rank_average_is_the_mean_rank_ties_broken_by_d_on_own_actions():
    # own ranks a > b > c; FQE ranks c > b > a: every mean rank is 2, so d on own actions decides.
    tied = [synthetic("a", [3.0] * 4, [1.0] * 4), synthetic("b", [2.0] * 4, [2.0] * 4),
            synthetic("c", [1.0] * 4, [3.0] * 4)]
    add_rank_average(tied)
    assert [round(c.offline[RANK_AVERAGE]) for c in tied] == [2, 2, 2]
    assert pick(tied).name == "a" and pick(tied).criterion == RANK_AVERAGE
    # FQE's first and own's second beats own's first and FQE's last.
    mixed = [synthetic("a", [3.0] * 4, [1.0] * 4), synthetic("b", [2.0] * 4, [3.0] * 4),
             synthetic("c", [1.0] * 4, [2.0] * 4)]
    add_rank_average(mixed)
    assert pick(mixed).name == "b" and pick(mixed).confidence == 1.0


def test_discriminator_logit_is_d_before_the_sigmoid_and_clip():
    torch.manual_seed(0)
    d = Discriminator(3, 2)
    obs, act, lp = torch.randn(64, 3) * 5, torch.rand(64, 2) * 2 - 1, torch.randn(64, 2) * 10
    logit = d.logit(obs, act, lp)
    torch.testing.assert_close(d(obs, act, lp), torch.sigmoid(logit).clamp(0.1, 0.9))


def constant_reward(ds: Dataset, terminal_every_step: bool, cut: bool) -> Dataset:
    """The reacher dataset with reward 1 per step, episodes ending terminal (or every step
    terminal, or cut by a time limit)."""
    arrays = {name: np.array(getattr(ds, name)) for name in ("observations", "actions", "stale", "timestamps")}
    arrays["rewards"] = np.ones(len(ds))
    last = np.zeros(len(ds), dtype=bool)
    last[[e.stop - 1 for e in ds.episodes]] = True
    arrays["terminals"] = np.ones(len(ds), dtype=bool) if terminal_every_step else (last & (not cut))
    arrays["timeouts"] = last & cut
    return Dataset(ds.path, ds.meta, arrays)


def test_fqe_values_follow_discounting_and_terminals(reacher):
    work, path, ds, _ = reacher
    policy = Checkpoint.load(train(path, "bc", work / "fqe_bc.safetensors", {"steps": 50})["checkpoint"])
    gamma, length = 0.9, ds.episodes[0].length
    value = lambda data: fqe(data, [policy, policy], steps=1500, gamma=gamma, lr=1e-3, target_every=25)  # noqa: E731
    ends = value(constant_reward(ds, False, False))  # sum of gamma^t over a 50-step episode: about 9.95
    np.testing.assert_allclose(ends, (1 - gamma ** length) / (1 - gamma), rtol=0.1)
    np.testing.assert_allclose(value(constant_reward(ds, True, False)), 1.0, rtol=0.1)  # every step ends it
    # Cut episodes bootstrap past the cut (their last transition has no next state and is left out).
    np.testing.assert_allclose(value(constant_reward(ds, False, True)), 1 / (1 - gamma), rtol=0.1)


def test_rank_scores_camera_policies_on_their_frames(tmp_path):
    path = tmp_path / "camera.oilds"
    ingest([REPO / "bags" / "reacher_camera_mixed_mcap"], CONFIG / "reacher_camera.yaml", path)
    ds = Dataset.load(path)
    held = [[i for i, label in enumerate(ds.labels()) if label == "expert"][-1]]
    short = {"steps": 2, "batch_size": 8}
    judge = train(path, "dwbc", tmp_path / "judge.safetensors", short, holdout=held)["checkpoint"]
    candidate = Checkpoint.load(train(path, "bc", tmp_path / "bc.safetensors", short, holdout=held)["checkpoint"])
    scorer = OfflineScorer(Checkpoint.load(judge), ds)
    scores = scorer.scores(candidate)
    assert set(scores) == set(CRITERIA) and all(np.isfinite(v) for v in scores.values())
    # The candidate acted on the held-out episode's own frames (not on the vector alone).
    info = ds.episodes[held[0]]
    episode = ds.episode(held[0])
    frames = {"top": np.asarray(ds.frames("top")[info.start:info.stop])}
    error = candidate.act_batch(episode.observations, frames) - episode.actions
    assert scores["action_mse"] == pytest.approx(-float((error ** 2).sum(-1).mean()), rel=1e-5)
    blind = candidate.act_batch(episode.observations, {"top": np.zeros_like(frames["top"])}) - episode.actions
    assert scores["action_mse"] != pytest.approx(-float((blind ** 2).sum(-1).mean()), rel=1e-5)
    with pytest.raises(ValueError, match=r"FQE scores vector observations only; dataset .*camera.oilds has cameras \(top\)"):
        fqe(ds, [candidate], steps=1)
