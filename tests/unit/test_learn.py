"""The learning algorithms (oil_nodes.learn): BC, COIL, DWBC, BCND. No ROS.

Tiny budgets throughout; each test checks a behaviour that a wrong
implementation would fail: the likelihood matches torch's, COIL's batched
scores match a per-trajectory reference and pick the most likely first, the
pool empties, the return filter follows its formula and drops what it should,
the DWBC discriminator separates expert from random data and the weights
follow the paper's and the code's formulas, BC on expert data beats BC on
random data in closed loop, and a stopped-and-resumed run ends with exactly
the weights of an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from oil_nodes.dataset import EpisodeInfo, statistics
from oil_nodes.learn import bc, bcnd, coil, dwbc
from oil_nodes.learn.policy import EnsembleTanhGaussianPolicy, TanhGaussianPolicy, build_policy, make_act_fn
from oil_nodes.learn.preprocessing import ActionScaler, Normalizer


class FakeDataset:
    """The part of oil_nodes.dataset.Dataset the algorithms read."""

    def __init__(self, episodes: list[tuple[np.ndarray, np.ndarray, float, str]], low, high, id_="fake"):
        obs = np.concatenate([e[0] for e in episodes]).astype(np.float64)
        act = np.concatenate([e[1] for e in episodes]).astype(np.float64)
        self.observations, self.actions = obs, act
        self.episodes, start = [], 0
        for i, (o, _, ret, label) in enumerate(episodes):
            self.episodes.append(EpisodeInfo(i, start, len(o), label, float(ret), "truncated"))
            start += len(o)
        self.spec = SimpleNamespace(action=SimpleNamespace(low=tuple(low), high=tuple(high)),
                                    relative_index=lambda: None)
        self.stats = statistics(obs, act)
        self.id = id_


def synthetic(n_expert=3, n_random=6, length=40, obs_dim=4, act_dim=2, seed=0, labelled=2, returns=None):
    """Expert episodes act a = 0.8 tanh(W s); random ones uniformly; the first
    ``labelled`` experts are labelled expert."""
    rng = np.random.default_rng(seed)
    W = rng.normal(size=(act_dim, obs_dim))
    eps = []
    for i in range(n_expert + n_random):
        s = rng.normal(size=(length, obs_dim))
        if i < n_expert:
            a, ret = 0.8 * np.tanh(s @ W.T), 100.0 - i
        else:
            a, ret = rng.uniform(-1, 1, size=(length, act_dim)), float(i)
        if returns is not None:
            ret = returns[i]
        eps.append((s, a, ret, "expert" if i < labelled else "unlabelled"))
    return FakeDataset(eps, [-1.0] * act_dim, [1.0] * act_dim)


def weights(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def assert_same_weights(a: torch.nn.Module, b: torch.nn.Module) -> None:
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def stop_after(algorithm, k: int):
    return lambda: algorithm.state["step"] >= k


def checkpoint_roundtrip(tensors: dict, meta: dict) -> tuple[dict, dict]:
    """What a checkpoint does to the state: plain tensors, JSON meta (no pickle)."""
    assert all(isinstance(v, torch.Tensor) for v in tensors.values())
    return {k: v.clone() for k, v in tensors.items()}, json.loads(json.dumps(meta))


# --------------------------------------------------------------------------
# Policy, normaliser, scaler.


def test_log_prob_is_torchs_tanh_gaussian():
    torch.manual_seed(0)
    pi = TanhGaussianPolicy(3, 2, (16, 16))
    obs = torch.randn(64, 3)
    act = torch.rand(64, 2) * 1.8 - 0.9
    mu, log_std = pi(obs)
    ref = TransformedDistribution(Normal(mu, log_std.exp()), TanhTransform()).log_prob(act)
    torch.testing.assert_close(pi.log_prob_per_dim(obs, act), ref, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(pi.log_prob(obs, act), ref.sum(-1), rtol=1e-4, atol=1e-4)
    # Actions at the limits are clipped (finite), and act() is tanh(mean).
    assert torch.isfinite(pi.log_prob(obs[:2], torch.ones(2, 2))).all()
    torch.testing.assert_close(pi.act(obs), torch.tanh(mu))
    # Fixed std: a constant, no std head.
    fixed = TanhGaussianPolicy(3, 2, (16,), fixed_std=1.0)
    assert fixed.log_std is None
    assert torch.allclose(fixed(obs)[1], torch.zeros(64, 2))


def test_policy_config_roundtrip_and_act_fn():
    for pi in (TanhGaussianPolicy(3, 2, (8, 8), 0.5, init="rlkit"), EnsembleTanhGaussianPolicy(3, 2, 3, (8,))):
        copy = build_policy(json.loads(json.dumps(pi.config())))
        copy.load_state_dict(pi.state_dict())
        x = torch.randn(5, 3)
        assert torch.equal(copy.act(x), pi.act(x))
    norm = Normalizer([1.0, 2.0, 3.0], [2.0, 0.0, 1.0])
    assert Normalizer.from_dict(json.loads(json.dumps(norm.to_dict()))) == norm
    np.testing.assert_allclose(norm.normalize(np.array([1.0, 2.0, 4.0])), [0.0, 0.0, 1.0 / 1.001])
    scaler = ActionScaler([-2.0, 0.0], [2.0, 1.0])
    assert ActionScaler.from_dict(scaler.to_dict()) == scaler
    np.testing.assert_allclose(scaler.to_unit([2.0, 0.25]), [1.0, -0.5])
    np.testing.assert_allclose(scaler.from_unit([-1.0, 0.0]), [-2.0, 0.5])
    act = make_act_fn(TanhGaussianPolicy(3, 2, (8,)), norm, scaler)(np.zeros(3))
    assert act.shape == (2,) and np.all(act >= scaler.low) and np.all(act <= scaler.high)


def test_ensemble_is_a_mixture():
    ens = EnsembleTanhGaussianPolicy(3, 2, members=4, hidden=(8,))
    obs, act = torch.randn(6, 3), torch.rand(6, 2) * 1.6 - 0.8
    member = ens.member_log_prob(obs, act)
    assert member.shape == (4, 6)
    torch.testing.assert_close(ens.log_prob(obs, act), torch.log(member.exp().mean(0)))
    a = ens.act(obs)
    mu, _ = ens(obs)
    # The "mode" action is one of the member modes.
    assert ((torch.tanh(mu) - a.unsqueeze(0)).abs().amax(-1) < 1e-6).any(0).all()


def test_config_validation():
    with pytest.raises(ValueError, match="unknown option"):
        coil.Config.from_dict({"num_trajectories": 2, "no_such_thing": 1})
    with pytest.raises(ValueError, match="selection"):
        coil.Config(selection="best")
    with pytest.raises(ValueError, match="weights"):
        dwbc.Config(weights="other")
    assert coil.Config.from_dict({"betas": [0.3, 0.99]}).betas == (0.3, 0.99)
    with pytest.raises(ValueError, match="no episode labelled expert"):
        dwbc.DWBC(synthetic(labelled=0), {"steps": 1})


# --------------------------------------------------------------------------
# BC.


def test_bc_variants_choose_episodes():
    ds = synthetic(n_expert=3, n_random=7, returns=[5, 9, 1, 7, 3, 8, 2, 6, 4, 0])
    assert bc.BC(ds, {"variant": "expert"}).episodes == [0, 1]
    assert bc.BC(ds, {"variant": "topk", "top_percent": 20}).episodes == [1, 5]  # ceil(20% of 10) = 2
    assert bc.BC(ds, {"variant": "topk", "top_percent": 25}).episodes == [1, 3, 5]  # ceil(2.5) = 3
    assert bc.BC(ds, {"variant": "all"}).episodes == list(range(10))


def _rollouts(task, act_fn, seeds):
    eps = []
    for s in seeds:
        reset = getattr(act_fn, "reset", None)
        if reset:
            reset(s)
        act = getattr(act_fn, "act", act_fn)
        task.reset(s)
        obs, acts, ret = [], [], 0.0
        for _ in range(task.max_episode_steps):
            o = task.observation()
            a = np.asarray(act(o), dtype=np.float64)
            step = task.step(a)
            obs.append(o)
            acts.append(a)
            ret += step.reward
            if step.terminated or step.truncated:
                break
        eps.append((np.array(obs), np.array(acts), ret, "expert"))
    return eps


def test_bc_on_expert_data_beats_bc_on_bad_data_in_closed_loop():
    """Reacher: doing nothing scores ~80 (the reward charges effort), so "bad"
    data are a full-effort spin, and BC on the expert must beat doing nothing."""
    from oil_nodes.sim import evaluate, make_demonstrator, make_task

    task = make_task("reacher")
    try:
        low, high = task.action_low, task.action_high
        expert = FakeDataset(_rollouts(task, make_demonstrator("reacher", "expert"), range(500, 508)), low, high)
        spin = FakeDataset(_rollouts(task, lambda obs: np.array([1.0, -1.0]), range(500, 508)), low, high)
        scores = {}
        for name, ds in (("expert", expert), ("spin", spin), ("zero", None)):
            if ds is None:
                act = lambda obs: np.zeros(2)  # noqa: E731
            else:
                algo = bc.BC(ds, {"steps": 600, "lr": 1e-3, "hidden": (64, 64)}, seed=0)
                algo.run()
                act = make_act_fn(algo.policy, algo.normalizer, algo.scaler)
            scores[name] = evaluate(task, act, range(900, 904)).normalized_score
    finally:
        task.close()
    assert scores["expert"] > scores["zero"] + 4.0, scores
    assert scores["expert"] > scores["spin"] + 50.0, scores


# --------------------------------------------------------------------------
# COIL.


def naive_scores(policy, data, ids, beta, rule):
    """Algorithm 1's loop, one trajectory at a time."""
    out = []
    with torch.no_grad():
        for e in ids:
            s, n = int(data.starts[e]), int(data.lengths[e])
            lp = np.sort(policy.log_prob(data.obs[s:s + n], data.act[s:s + n]).numpy())
            if rule == "paper":
                k = min(int(math.floor(beta * n)), n - 1)
            else:
                t_id = int(coil.CODE_QUANTILE * n)
                k = n - t_id if t_id > 0 else 0
            out.append(lp[k])
    return np.array(out)


@pytest.mark.parametrize("rule", ["paper", "code"])
def test_coil_batched_scores_match_per_trajectory_reference(rule):
    rng = np.random.default_rng(1)
    eps = [(rng.normal(size=(n, 3)), rng.uniform(-1, 1, size=(n, 2)), 0.0, "unlabelled") for n in (1, 7, 20, 33, 60, 2)]
    algo = coil.COIL(FakeDataset(eps, [-1, -1], [1, 1]), {"score_rule": rule, "hidden": (16,), "fixed_std": 1.0,
                                                          "pretrain_steps": 0})
    ids = [5, 0, 3, 1, 4, 2]
    np.testing.assert_allclose(algo.scores(ids), naive_scores(algo.policy, algo.data, ids, 0.05, rule), rtol=1e-5, atol=1e-5)


def test_coil_picks_most_likely_first_and_empties_the_pool():
    ds = synthetic(n_expert=3, n_random=5, length=30, labelled=0)
    cfg = {"num_trajectories": 2, "loops_per_trajectory": 3, "hidden": (32,), "alpha": 0.0, "log_every": 1,
           "pretrain_steps": 0}
    algo = coil.COIL(ds, cfg, seed=0)
    seen = []
    for stage in range(4):
        # Stop between stages (trained, not yet picked), score by hand, then let it pick.
        algo.run(should_stop=lambda: not algo.state["in_stage"] and len(algo.state["stages"]) == stage)
        assert algo.state["stage"] == stage and not algo.state["in_stage"]
        pool = list(algo.state["pool"])
        ref = naive_scores(algo.policy, algo.data, pool, 0.05, "paper")
        expect = [pool[i] for i in np.argsort(-ref, kind="stable")[:2]]
        algo.run(should_stop=lambda: algo.state["in_stage"] and len(algo.state["stages"]) == stage + 1)
        rec = algo.state["stages"][stage]
        assert sorted(rec["picked"]) == sorted(expect), (stage, rec, ref)
        assert rec["picked_scores"][0] >= rec["picked_scores"][-1]
        assert not set(rec["picked"]) & set(algo.state["pool"])
        seen += rec["picked"]
    progress = []
    metrics = algo.run(callback=progress.append)
    assert metrics["finished"] and metrics["pool_size"] == 0 and metrics["stop_reason"] == "the pool is empty"
    assert sorted(seen) == list(range(8)) and metrics["num_stages"] == 4
    assert metrics["steps"] == 4 * 2 * 3  # L x N per stage
    assert {"step", "total_steps", "stage", "pool_size", "return_filter", "losses", "elapsed_s"} <= set(progress[-1])
    assert progress[-1]["pool_size"] == 0 and math.isfinite(progress[-1]["return_filter"])


def test_coil_return_filter_follows_formula_and_drops_low_returns():
    returns = [10.0, 3.0, -5.0, 8.0, 1.0, -2.0, 6.0, 0.5, 4.0, 7.0]
    ds = synthetic(n_expert=3, n_random=7, length=20, labelled=0, returns=returns)
    algo = coil.COIL(ds, {"num_trajectories": 2, "loops_per_trajectory": 2, "alpha": 0.5, "hidden": (16,),
                          "pretrain_steps": 0})
    metrics = algo.run()
    v = min(0.0, min(returns))  # filter_init "data_min" (code)
    assert metrics["stages"]
    for rec in metrics["stages"]:
        v = 0.5 * v + 0.5 * min(rec["picked_returns"])
        assert rec["return_filter"] == pytest.approx(v)
        assert all(returns[e] < v for e in rec["dropped"])
    used = [e for r in metrics["stages"] for e in r["picked"]] + [e for r in metrics["stages"] for e in r["dropped"]]
    assert sorted(used) == list(range(10))  # every trajectory picked or filtered, once
    assert any(r["dropped"] for r in metrics["stages"])
    # Each stage's survivors have R >= V: nothing left in the pool below the filter.
    for i, rec in enumerate(metrics["stages"][:-1]):
        later = {e for r in metrics["stages"][i + 1:] for e in r["picked"] + r["dropped"]}
        assert all(returns[e] >= rec["return_filter"] for e in later)


def test_coil_filter_per_epoch_and_paper_init():
    returns = [float(r) for r in range(1, 11)]
    ds = synthetic(n_expert=3, n_random=7, length=10, labelled=0, returns=returns)
    cfg = {"num_trajectories": 1, "loops_per_trajectory": 1, "alpha": 0.5, "hidden": (8,), "pretrain_steps": 0,
           "filter_update": "epoch", "stages_per_epoch": 4, "filter_init": "zero"}
    stages = coil.COIL(ds, cfg).run()["stages"]
    assert [r["filter_updated"] for r in stages[:4]] == [False, False, False, True]
    assert stages[3]["return_filter"] == pytest.approx(0.5 * min(e for r in stages[:4] for e in r["picked_returns"]))


def test_coil_threshold_selection():
    ds = synthetic(n_expert=2, n_random=4, length=10, labelled=0)
    base = {"num_trajectories": 2, "loops_per_trajectory": 1, "hidden": (8,), "selection": "threshold", "pretrain_steps": 0}
    # Nothing meets a density threshold of eps_c = 1 (log 0): "stop" ends the curriculum with the pool left.
    m = coil.COIL(ds, {**base, "epsilon": 0.0, "threshold_fallback": "stop", "fixed_std": 0.05}).run()
    assert m["finished"] and m["pool_size"] == 6 and "threshold" in m["stop_reason"]
    # "closest" takes the single most likely one instead, and the run still empties the pool.
    m = coil.COIL(ds, {**base, "epsilon": 0.0, "threshold_fallback": "closest", "fixed_std": 0.05, "alpha": 0.0}).run()
    assert m["pool_size"] == 0 and all(len(r["picked"]) == 1 and r["qualified"] == 0 for r in m["stages"])
    # A loose threshold admits everything: the same as top-N.
    loose = coil.COIL(ds, {**base, "epsilon": 1e9, "alpha": 0.0}).run()["order"]
    top_n = coil.COIL(ds, {**base, "selection": "top_n", "alpha": 0.0}).run()["order"]
    assert loose == top_n


# --------------------------------------------------------------------------
# DWBC.


def test_dwbc_weights_follow_the_formulas():
    d_e = torch.tensor([0.1, 0.5, 0.9, 0.3])
    d_o = torch.tensor([0.2, 0.5, 0.8, 0.49])
    alpha, eta = 7.5, 0.5
    w_e, w_o = dwbc.bc_weights(d_e, d_o, alpha, eta, "paper")
    torch.testing.assert_close(w_e, alpha - eta / (d_e * (1 - d_e)))
    torch.testing.assert_close(w_o, 1 / (1 - d_o))
    w_e, w_o = dwbc.bc_weights(d_e, d_o, alpha, eta, "code", zero_low_d=True)
    torch.testing.assert_close(w_e, alpha - 1 - eta / (d_e * (1 - d_e)))
    torch.testing.assert_close(w_o, torch.tensor([0.0, 1.0, 4.0, 0.0]))  # d/(1-d), d < 0.5 -> 0
    # The code's loss, literally: alpha mean(bc) - mean(corr_e) + mean(corr_o).
    lp_e, lp_o = torch.randn(4), torch.randn(4)
    d_o_z = torch.where(d_o < 0.5, torch.zeros_like(d_o), d_o)
    code = alpha * (-lp_e).mean() - (-lp_e * (eta / (d_e * (1 - d_e)) + 1)).mean() + (-lp_o * (1 / (1 - d_o_z) - 1)).mean()
    torch.testing.assert_close(dwbc.policy_loss(lp_e, lp_o, w_e, w_o), code)
    # The PU objective.
    pu = eta * (-d_e.log()).mean() + (-(1 - d_o).log()).mean() - eta * (-(1 - d_e).log()).mean()
    torch.testing.assert_close(dwbc.discriminator_loss(d_e, d_o, eta), pu)
    # log pi features: clipped to [-20, 10], rescaled to [0, 1].
    f = dwbc.logpi_features(torch.tensor([[-30.0, 10.0, -5.0]]))
    torch.testing.assert_close(f, torch.tensor([[0.0, 1.0, 0.5]]))


def test_exclude_failed_leaves_out_the_episodes_that_fell():
    """BC-expert and DWBC with exclude_failed: the labelled episode that ended terminated with
    less return than those that ran their time is left out of D_e, the unlabelled ones that fell
    (against D_o's own median) out of D_o; one ended early with more return stays."""
    ds = synthetic(n_expert=4, n_random=4, labelled=3, returns=[9, 2, 10, 7, 1, 3, 6, 2])
    ended = {1: "terminated", 2: "terminated", 4: "terminated", 5: "terminated"}  # 2 scored above D_e's median 9
    ds.episodes = [dataclasses.replace(e, outcome=ended.get(e.index, e.outcome)) for e in ds.episodes]
    assert bc.BC(ds, {"variant": "expert"}).episodes == [0, 1, 2]
    assert bc.BC(ds, {"variant": "expert", "exclude_failed": True}).episodes == [0, 2]
    both = dwbc.DWBC(ds, {"exclude_failed": True})
    assert both.expert_episodes == [0, 2] and both.unlabelled_episodes == [3, 6, 7]  # 4 (1) and 5 (3): under D_o's 6
    assert dwbc.DWBC(ds, {}).unlabelled_episodes == [3, 4, 5, 6, 7]


def test_dwbc_discriminator_separates_expert_from_random():
    ds = synthetic(n_expert=4, n_random=8, length=50, labelled=4, obs_dim=4)
    algo = dwbc.DWBC(ds, {"steps": 300, "d_update_every": 1, "batch_size": 128, "hidden": (64, 64),
                          "lr": 1e-3, "d_lr": 1e-3}, seed=0)
    m = algo.run()
    assert m["mean_d_expert"] > m["mean_d_unlabelled"] + 0.3, m
    assert algo.policy_score() == pytest.approx(m["mean_d_expert"])


def test_dwbc_stability_options_bound_the_weights():
    ds = synthetic(n_expert=4, n_random=8, length=50, labelled=2, obs_dim=4)
    base = {"steps": 60, "d_update_every": 1, "batch_size": 64, "hidden": (32,), "d_lr": 1e-2}
    plain = dwbc.DWBC(ds, base, seed=0)
    for _ in range(60):
        losses = plain.train_step()
    assert float(losses["weight_unlabelled"]) > 1.0 and float(losses["weight_expert"]) < 3.0  # d separates the sets
    capped = dwbc.DWBC(ds, {**base, "unlabelled_weight_cap": 1.0, "labelled_weight_floor": 3.0}, seed=0)
    for _ in range(60):
        losses = capped.train_step()
    assert float(losses["weight_unlabelled"]) <= 1.0 and float(losses["weight_expert"]) >= 3.0
    # d's clip on D_o only: the discriminator itself runs free, D_o's d stays inside the clip.
    free = dwbc.DWBC(ds, {**base, "d_clip_on": "unlabelled"}, seed=0)
    assert free.discriminator.clip == (1e-6, 1 - 1e-6)
    for _ in range(60):
        losses = free.train_step()
    assert 0.1 - 1e-6 <= float(losses["d_unlabelled"]) <= 0.9 + 1e-6 < float(losses["d_expert"])
    with pytest.raises(ValueError, match="d_clip_on unlabelled needs a d_clip"):
        dwbc.DWBC(ds, {**base, "d_clip_on": "unlabelled", "d_clip": None})


def test_dwbc_discriminator_updates_every_n_steps():
    ds = synthetic()
    algo = dwbc.DWBC(ds, {"steps": 99, "d_update_every": 100, "hidden": (8,)})
    before = weights(algo.discriminator)
    algo.run()
    assert_same_weights_dict = all(torch.equal(before[k], v) for k, v in weights(algo.discriminator).items())
    assert assert_same_weights_dict  # 99 policy steps: no discriminator step yet (code: from the 100th)
    algo2 = dwbc.DWBC(ds, {"steps": 100, "d_update_every": 100, "hidden": (8,)})
    algo2.run()
    assert not all(torch.equal(before[k], v) for k, v in weights(algo2.discriminator).items())


@pytest.mark.parametrize("cls,cfg", [(bc.BC, {"steps": 6, "hidden": (8,), "batch_size": 16}),
                                     (dwbc.DWBC, {"steps": 6, "d_update_every": 2, "hidden": (8,), "batch_size": 16})],
                         ids=["bc", "dwbc"])
def test_policy_average_is_the_polyak_average_the_checkpoint_holds(cls, cfg):
    """The checkpoint's policy is avg <- 0.8 avg + 0.2 w after every step, from the initial
    weights; the training itself (the last step's policy, d) is the plain run's."""
    ds = synthetic(labelled=2)
    plain, averaged = cls(ds, cfg, seed=2), cls(ds, {**cfg, "policy_average": 0.8}, seed=2)
    expected = weights(plain.policy)
    for step in range(1, cfg["steps"] + 1):
        plain.run(should_stop=stop_after(plain, step))
        expected = {k: 0.8 * v + 0.2 * w for (k, v), w in zip(expected.items(), weights(plain.policy).values())}
    averaged.run()
    assert_same_weights(plain.policy, averaged.member_module("policy", 0))
    if cls is dwbc.DWBC:
        assert_same_weights(plain.discriminator, averaged.discriminator)
    exported = weights(averaged.member(0).policy)
    for k, v in expected.items():
        torch.testing.assert_close(exported[k], v, rtol=1e-5, atol=1e-6, msg=k)
    assert any(not torch.equal(exported[k], v) for k, v in weights(plain.policy).items())  # not the last step's
    with pytest.raises(ValueError, match="policy_average must be in"):
        cls(ds, {**cfg, "policy_average": 1.0})


# --------------------------------------------------------------------------
# BCND.


def test_bcnd_reweights_towards_the_mode():
    # Mostly expert data plus a minority of random actions: after an iteration
    # the random pairs should weigh less than the expert ones.
    ds = synthetic(n_expert=6, n_random=2, length=40, labelled=0)
    algo = bcnd.BCND(ds, {"members": 3, "iterations": 2, "steps_per_iteration": 150, "hidden": (32, 32), "lr": 1e-3})
    m = algo.run()
    assert m["finished"] and len(m["iterations"]) == 2
    w = algo.weights
    n_exp = 6 * 40
    assert float(w[:n_exp].mean()) > 2.0 * float(w[n_exp:].mean())
    assert isinstance(algo.policy, EnsembleTanhGaussianPolicy)


# --------------------------------------------------------------------------
# Resume: stopped, saved, loaded into a new instance, finished == uninterrupted.

IMAGE_OPTIONS = {"encoder_channels": (4, 4), "encoder_keypoints": 3, "shift_pad": 2}  # tiny, for speed
RESUME_CASES = [
    (bc.BC, {"steps": 40, "hidden": (16, 16), "batch_size": 32}, [17]),
    (coil.COIL, {"num_trajectories": 2, "loops_per_trajectory": 4, "pretrain_steps": 5, "hidden": (16,),
                 "batch_size": 32, "alpha": 0.3, "fixed_std": 1.0}, [3, 11, 21, 30]),  # pretrain, mid-stage, between stages
    (dwbc.DWBC, {"steps": 30, "d_update_every": 7, "hidden": (16,), "batch_size": 32}, [13]),
    (bcnd.BCND, {"members": 2, "iterations": 2, "steps_per_iteration": 8, "hidden": (8,), "batch_size": 16}, [5, 11]),
    (dwbc.DWBC, {"steps": 20, "d_update_every": 3, "hidden": (16,), "batch_size": 32, "policy_average": 0.9}, [9]),
    # Image observations (a camera beside the vector): the encoder, the random shift's draws, the frame reads
    (bc.BC, {"steps": 12, "hidden": (8,), "batch_size": 8, **IMAGE_OPTIONS}, [5]),
    (coil.COIL, {"num_trajectories": 1, "loops_per_trajectory": 3, "pretrain_steps": 2, "hidden": (8,),
                 "batch_size": 8, "fixed_std": 1.0, **IMAGE_OPTIONS}, [1, 4]),
    (dwbc.DWBC, {"steps": 10, "d_update_every": 3, "hidden": (8,), "batch_size": 8, **IMAGE_OPTIONS}, [4]),
    (bcnd.BCND, {"members": 2, "iterations": 2, "steps_per_iteration": 4, "hidden": (8,), "batch_size": 8,
                 **IMAGE_OPTIONS}, [3, 6]),
]
RESUME_IDS = [c[0].name + ("_images" if "shift_pad" in c[1] else "_average" if "policy_average" in c[1] else "")
              for c in RESUME_CASES]


def case_dataset(cfg, tmp_path):
    """The synthetic vector dataset, or with image options the camera one (tests/camera_bags.py)."""
    if "shift_pad" in cfg:
        from camera_bags import image_dataset

        return image_dataset(tmp_path / "images.oilds")
    return synthetic(labelled=2, returns=[3, 1, 4, 1, 5, 9, 2, 6, 5])


@pytest.mark.parametrize("cls,cfg,stops", RESUME_CASES, ids=RESUME_IDS)
def test_resume_is_bit_for_bit(cls, cfg, stops, tmp_path):
    ds = case_dataset(cfg, tmp_path)
    full = cls(ds, cfg, seed=3)
    expected = full.run()
    algo = cls(ds, cfg, seed=3)
    for k in stops:  # stop, save, rebuild, load: several times in one run
        m = algo.run(should_stop=stop_after(algo, k))
        assert not m["finished"] and m["steps"] == k
        tensors, meta = checkpoint_roundtrip(*algo.state_dict())
        algo = cls(ds, cfg, seed=3)
        algo.load_state_dict(tensors, meta)
    final = algo.run()
    assert final["finished"] and final["steps"] == expected["steps"]
    assert_same_weights(full.policy, algo.policy)
    if cls is dwbc.DWBC:
        assert_same_weights(full.discriminator, algo.discriminator)
    if cls is coil.COIL:
        assert final["stages"] == expected["stages"]


def test_resume_refuses_other_config_or_dataset():
    ds = synthetic()
    algo = bc.BC(ds, {"steps": 3, "hidden": (8,)})
    algo.run()
    tensors, meta = algo.state_dict()
    with pytest.raises(ValueError, match="lr"):
        bc.BC(ds, {"steps": 3, "hidden": (8,), "lr": 1e-2}).load_state_dict(tensors, meta)
    other = synthetic()
    other.id = "another"
    with pytest.raises(ValueError, match="dataset"):
        bc.BC(other, {"steps": 3, "hidden": (8,)}).load_state_dict(tensors, meta)
    with pytest.raises(ValueError, match="algorithm"):
        dwbc.DWBC(ds, {"steps": 3, "hidden": (8,)}).load_state_dict(tensors, meta)


# --------------------------------------------------------------------------
# Batched seeds: K seeds in one run, each the single run of its seed.

BATCH_CASES = [
    (bc.BC, {"steps": 25, "hidden": (16, 16), "batch_size": 32}),
    (bc.BC, {"steps": 25, "hidden": (16,), "batch_size": 32, "variant": "expert"}),
    (bc.BC, {"steps": 25, "hidden": (16,), "batch_size": 32, "variant": "topk", "top_percent": 30}),
    (coil.COIL, {"num_trajectories": 2, "loops_per_trajectory": 4, "pretrain_steps": 5, "hidden": (16,),
                 "batch_size": 32, "alpha": 0.3}),
    (dwbc.DWBC, {"steps": 25, "d_update_every": 3, "hidden": (16,), "batch_size": 32}),
    (bcnd.BCND, {"members": 2, "iterations": 2, "steps_per_iteration": 8, "hidden": (8,), "batch_size": 16}),
]
BATCH_IDS = ["bc", "bc_expert", "bc_topk", "coil", "dwbc", "bcnd"]


def member_tensors(algo, k: int) -> dict[str, torch.Tensor]:
    out = {f"policy.{n}": v for n, v in algo.member_module("policy", k).state_dict().items()}
    disc = algo.member_module("discriminator", k)
    if disc is not None:
        out.update({f"discriminator.{n}": v for n, v in disc.state_dict().items()})
    return out


@pytest.mark.parametrize("cls,cfg", BATCH_CASES, ids=BATCH_IDS)
def test_seed_k_of_a_batched_run_is_the_single_run_of_seed_k(cls, cfg):
    ds = synthetic(labelled=2, returns=[3, 1, 4, 1, 5, 9, 2, 6, 5])
    seeds = [3, 1, 4]
    batched = cls(ds, cfg, seeds=seeds)
    m = batched.run()
    assert m["seeds"] == seeds and [r["seed"] for r in m["members"]] == seeds
    for k, seed in enumerate(seeds):
        single = cls(ds, cfg, seed=seed)
        ms = single.run()
        mine, theirs = member_tensors(batched, k), member_tensors(single, 0)
        assert mine.keys() == theirs.keys()
        for name in mine:  # float tolerance; on the CPU they are in fact equal bit for bit
            torch.testing.assert_close(mine[name], theirs[name], rtol=1e-6, atol=1e-7, msg=name)
        assert m["members"][k]["steps"] == ms["steps"]
        if cls is coil.COIL:  # each seed its own pool and curriculum
            assert m["members"][k]["stages"] == ms["stages"]
    # ... and the seeds differ from each other.
    a, b = member_tensors(batched, 0), member_tensors(batched, 1)
    assert all((a[n] - b[n]).abs().max() > 1e-4 for n in a if n.endswith("weight"))


def test_coil_seeds_follow_their_own_curricula():
    ds = synthetic(n_expert=3, n_random=5, length=30, labelled=0, returns=[8, 7, 6, 5, 4, 3, 2, 1])
    cfg = {"num_trajectories": 1, "loops_per_trajectory": 3, "pretrain_steps": 0, "hidden": (16,), "alpha": 0.5,
           "batch_size": 16}
    m = coil.COIL(ds, cfg, seeds=[0, 1, 2, 3]).run()
    orders = [tuple(r["order"]) for r in m["members"]]
    assert len(set(orders)) > 1, orders  # the picks depend on each seed's policy
    # A seed whose pool empties early stops stepping; the others go on.
    steps = [r["steps"] for r in m["members"]]
    assert all(r["finished"] for r in m["members"])
    assert steps == [3 * r["num_stages"] for r in m["members"]]


@pytest.mark.parametrize("cls,cfg", [BATCH_CASES[3], BATCH_CASES[4], BATCH_CASES[5]], ids=["coil", "dwbc", "bcnd"])
def test_batched_resume_is_bit_for_bit_and_each_seed_resumes_alone(cls, cfg):
    ds = synthetic(labelled=2, returns=[3, 1, 4, 1, 5, 9, 2, 6, 5])
    seeds = [5, 2]
    full = cls(ds, cfg, seeds=seeds)
    full.run()
    algo = cls(ds, cfg, seeds=seeds)
    algo.run(should_stop=stop_after(algo, 11))
    states = [checkpoint_roundtrip(*algo.member_state_dict(k)) for k in range(2)]
    resumed = cls(ds, cfg, seeds=seeds)
    resumed.load_state_dicts(states)
    resumed.run()
    alone = cls(ds, cfg, seed=2)  # seed 2's state from the batch, finished as a single run
    alone.load_state_dict(*states[1])
    alone.run()
    for k in range(2):
        assert member_tensors(full, k).keys() == member_tensors(resumed, k).keys()
        for name, v in member_tensors(full, k).items():
            assert torch.equal(v, member_tensors(resumed, k)[name]), name
    for name, v in member_tensors(full, 1).items():
        assert torch.equal(v, member_tensors(alone, 0)[name]), name
    with pytest.raises(ValueError, match="seed"):
        cls(ds, cfg, seed=7).load_state_dict(*states[0])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
@pytest.mark.parametrize("cls,cfg", BATCH_CASES, ids=BATCH_IDS)
def test_batched_seeds_on_cuda_match_the_cpu(cls, cfg):
    """The same run on a GPU: the seeds' minibatch streams differ between devices (each device's
    generator), so this compares a GPU batch with GPU single runs, and checks the state moves to CPU."""
    ds = synthetic(labelled=2, returns=[3, 1, 4, 1, 5, 9, 2, 6, 5])
    batched = cls(ds, cfg, device="cuda", seeds=[3, 1])
    batched.run()
    single = cls(ds, cfg, device="cuda", seed=1)
    single.run()
    for name, v in member_tensors(batched, 1).items():
        assert v.device.type == "cuda"
        torch.testing.assert_close(v, member_tensors(single, 0)[name], rtol=1e-4, atol=1e-5, msg=name)
    tensors, meta = batched.member_state_dict(0)
    assert all(t.device.type == "cpu" for t in tensors.values()) and meta["device_type"] == "cuda"


def test_a_state_saved_before_batched_seeds_still_resumes_bit_for_bit():
    """tests/unit/artifacts/bc_state_before_batched_seeds.safetensors: BC (seed 3, stopped at step 13)
    saved by the code before batched seeds (torch.optim.Adam's state, one generator)."""
    from pathlib import Path

    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(__file__).parent / "artifacts" / "bc_state_before_batched_seeds.safetensors"
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads(f.metadata()["meta"])
    assert "param_groups" in meta["optimizers"]["policy"]  # the old format
    ds = synthetic(labelled=2, returns=[3, 1, 4, 1, 5, 9, 2, 6, 5])
    cfg = {"steps": 40, "hidden": (16, 16), "batch_size": 32}
    resumed = bc.BC(ds, cfg, seed=3)
    resumed.load_state_dict(load_file(str(path)), meta)
    assert resumed.state["step"] == 13
    # The same state in today's format resumes to the same weights, bit for bit ...
    again = bc.BC(ds, cfg, seed=3)
    again.load_state_dict(*resumed.state_dict())
    resumed.run()
    again.run()
    assert_same_weights(again.policy, resumed.policy)
    # ... and as the run from scratch does. The state was computed on the machine that wrote it,
    # whose float kernels may round the last bit otherwise (seen: 3e-8 at step 13 on another CPU),
    # so that comparison allows a few ulps; a state read wrongly (moments, step, generator) is far off.
    full = bc.BC(ds, cfg, seed=3)
    full.run()
    for name, value in weights(full.policy).items():
        torch.testing.assert_close(weights(resumed.policy)[name], value, rtol=0, atol=1e-6, msg=name)


def test_seeds_at_different_steps_do_not_share_a_run():
    ds = synthetic()
    cfg = {"steps": 20, "hidden": (8,), "batch_size": 16}
    a, b = bc.BC(ds, cfg, seed=0), bc.BC(ds, cfg, seed=1)
    a.run(should_stop=stop_after(a, 5))
    b.run(should_stop=stop_after(b, 7))
    with pytest.raises(ValueError, match="different steps"):
        bc.BC(ds, cfg, seeds=[0, 1]).load_state_dicts([a.state_dict(), b.state_dict()])


def test_relative_actions_are_steps_from_the_observed_joints(tmp_path):
    """With action.relative_to the policy's [-1, 1] is the step from each joint's measured position
    to its target, in the box of the steps the data takes; acting adds the position back."""
    from conftest import CONFIG, REPO
    from oil_nodes.checkpoint import Checkpoint
    from oil_nodes.dataset import Dataset
    from oil_nodes.ingest import ingest
    from oil_nodes.spec import TaskSpec
    from oil_nodes.train import train

    spec = TaskSpec.load(CONFIG / "panda_push.yaml").to_dict()
    spec["action"]["relative_to"] = "/joint_states/position"
    spec["action"]["max_step"] = 0.2  # rad per control period (the expert's steps reach 0.19)
    (tmp_path / "spec.yaml").write_text(json.dumps(spec))
    ingest([REPO / "bags" / "panda_push_mixed_mcap"], tmp_path / "spec.yaml", tmp_path / "push.oilds")
    ds = Dataset.load(tmp_path / "push.oilds")
    index = ds.spec.relative_index()
    steps = ds.actions - ds.observations[:, index]
    scaler = ActionScaler.from_spec(ds.spec)
    assert scaler.relative and np.all(scaler.high == 0.2) and np.all(scaler.low == -0.2)
    unit = scaler.to_unit(ds.actions, ds.observations)
    np.testing.assert_allclose(unit, np.clip(steps / 0.2, -1, 1))  # the random level's larger steps clip
    inside = np.all(np.abs(steps) <= 0.2, axis=1)
    assert inside.mean() > 0.5
    np.testing.assert_allclose(scaler.from_unit(unit, ds.observations)[inside], ds.actions[inside], atol=1e-12)
    with pytest.raises(ValueError, match="relative actions need the observation"):
        scaler.to_unit(ds.actions)

    ck = Checkpoint.load(train(ds.path, "bc_expert", tmp_path / "bc.safetensors", {"steps": 200})["checkpoint"])
    assert ck.scaler == scaler and ck.meta["scaler"]["offset_index"] == index
    obs = ds.observations[:50]
    acted = ck.act_batch(obs)
    step = acted - obs[:, index]
    assert np.all(np.abs(step) <= scaler.high + 1e-9)  # a step from where each joint is, inside its box
    with torch.no_grad():
        unit = ck.policy.act(ck.normalized(obs)).double().numpy()
    np.testing.assert_allclose(acted, np.clip(obs[:, index] + np.clip(unit * 0.2, -0.2, 0.2), ck.low, ck.high))
    # Fitted: closer to the expert's targets than holding the joints where they are.
    expert = [i for i, label in enumerate(ds.labels()) if label == "expert"]
    rows = np.concatenate([np.arange(ds.episodes[i].start, ds.episodes[i].stop) for i in expert])
    err = ck.act_batch(ds.observations[rows]) - ds.actions[rows]
    hold = ds.observations[rows][:, index] - ds.actions[rows]
    assert (err ** 2).mean() < 0.5 * (hold ** 2).mean()
