"""Fitted Q evaluation (FQE): the standard offline estimate of a policy's value.

For each candidate policy pi, a Q network is fitted to the dataset's
transitions by repeated regression onto r + gamma (1 - terminal) Q'(s', pi(s')),
where Q' is a copy of Q refreshed every ``target_every`` steps (Le, Voloshin
and Yue 2019; Paine et al. 2020 use it to rank offline policies). The estimate
is the mean of Q(s0, pi(s0)) over the dataset's episode starts: pi's
discounted return from the task's initial states, in reward units.

Why it is written here rather than taken from d3rlpy (whose ``FQE`` is the
maintained one): d3rlpy's FQE evaluates a d3rlpy algorithm object over its own
dataset class, and pulls in gym/gymnasium; our candidates are checkpoints with
their own normaliser and action scaling. What FQE needs is small: every
candidate's deterministic action at every next state (computed once), and K
Q networks regressed together. The K networks are one batched model
(``learn.stacked``), so ranking 24 candidates costs one batched run.

Transitions whose episode was cut (a time limit, the end of a log) have no
next state to bootstrap from and are left out of the regression; a terminal
transition's target is its reward alone.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from oil_nodes.learn.base import seeded_init
from oil_nodes.learn.preprocessing import ActionScaler, Normalizer
from oil_nodes.learn.stacked import Adam, Stack


def q_network(in_dim: int, hidden: Sequence[int]) -> nn.Module:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(in_dim, h), nn.ReLU()]
        in_dim = h
    return nn.Sequential(*layers, nn.Linear(in_dim, 1))


def transitions(dataset: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, next rows, terminal) of every transition with a target: every row of an episode
    but a last one the task did not end (a cut episode has no next state there). A terminal
    row's next row is itself, masked by terminal."""
    terminals = np.asarray(dataset.terminals, dtype=bool)
    rows, nxt = [], []
    for e in dataset.episodes:
        if e.length == 0:
            continue
        r = np.arange(e.start, e.stop)
        keep = r if terminals[e.stop - 1] else r[:-1]
        rows.append(keep)
        nxt.append(np.minimum(keep + 1, e.stop - 1))
    if not rows or not sum(map(len, rows)):
        raise ValueError(f"dataset {dataset.path}: no transitions for FQE")
    rows_all = np.concatenate(rows)
    return rows_all, np.concatenate(nxt), terminals[rows_all]


def fqe(dataset: Any, candidates: Sequence[Any], **options: Any) -> np.ndarray:
    """FQE estimates [K] of ``candidates`` (checkpoints: ``act_batch`` on raw observations)
    on ``dataset``: the mean of Q(s0, pi(s0)) over its episode starts (options: ``fqe_start_values``')."""
    return fqe_start_values(dataset, candidates, **options).mean(-1)


def fqe_start_values(dataset: Any, candidates: Sequence[Any], steps: int = 20_000, gamma: float = 0.99,
                     batch_size: int = 256, lr: float = 1e-4, target_every: int = 100,
                     hidden: Sequence[int] = (256, 256), seed: int = 0, device: str = "cpu",
                     progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """Q(s0, pi(s0)) [K, starts] of each candidate at each non-empty episode's start, in episode order."""
    if dataset.spec.cameras:
        # Its Q network reads the vector alone, and a camera task's vector leaves out what the camera shows.
        raise ValueError(f"FQE scores vector observations only; dataset {dataset.path} has cameras "
                         f"({', '.join(c.name for c in dataset.spec.cameras)}): rank it without FQE")
    dev = torch.device(device)
    normalizer = Normalizer.from_dataset(dataset)
    scaler = ActionScaler.from_spec(dataset.spec)
    obs_raw = np.asarray(dataset.observations, dtype=np.float64)
    rows, nxt, done = transitions(dataset)
    starts = np.array([e.start for e in dataset.episodes if e.length > 0])
    as_tensor = lambda x: torch.from_numpy(np.array(x, dtype=np.float32)).to(dev)  # noqa: E731  (a copy: mmaps are read-only)
    obs = as_tensor(normalizer.normalize(obs_raw))
    act = as_tensor(scaler.to_unit(np.asarray(dataset.actions, dtype=np.float64), obs_raw))
    reward = as_tensor(np.asarray(dataset.rewards, dtype=np.float64))
    # Every candidate's action at every state, once: [K, N, act_dim] (unit scale, as Q sees actions).
    pi = torch.stack([as_tensor(scaler.to_unit(c.act_batch(obs_raw), obs_raw)) for c in candidates])
    K, act_dim = len(candidates), act.shape[1]
    rows_t, nxt_t = torch.as_tensor(rows, device=dev), torch.as_tensor(nxt, device=dev)
    not_done = as_tensor(~done)
    q = Stack([seeded_init(seed * 1000 + k, lambda: q_network(obs.shape[1] + act_dim, hidden))
               for k in range(K)]).to(dev)
    target = copy.deepcopy(q.module).requires_grad_(False)
    opt = Adam(q.parameters(), K, lr)
    g = torch.Generator(device=dev)
    g.manual_seed(seed)

    def q_in(states: Tensor, actions: Tensor) -> Tensor:  # [B, obs] and [K, B, act] -> [K, B, in]
        return torch.cat([states.expand(K, -1, -1), actions], -1)

    for step in range(1, steps + 1):
        pick = torch.randint(rows_t.numel(), (batch_size,), generator=g, device=dev)
        i, j = rows_t[pick], nxt_t[pick]
        with torch.no_grad():
            y = reward[i] + gamma * not_done[pick] * target(q_in(obs[j], pi[:, j])).squeeze(-1)
        pred = q.module(q_in(obs[i], act[i].expand(K, -1, -1))).squeeze(-1)
        loss = ((pred - y) ** 2).mean(-1)
        opt.zero_grad()
        loss.sum().backward()  # independent members: the sum gives each its own gradient
        opt.step()
        if step % target_every == 0:
            target.load_state_dict(q.module.state_dict())
        if progress is not None and (step % 1000 == 0 or step == steps):
            progress(step, steps)
    with torch.no_grad():
        s0 = torch.as_tensor(starts, device=dev)
        values = q.module(q_in(obs[s0], pi[:, s0])).squeeze(-1)
    return values.cpu().numpy().astype(np.float64)
