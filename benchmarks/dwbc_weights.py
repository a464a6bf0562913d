#!/usr/bin/env python3
"""Where a trained DWBC policy's behaviour-cloning weight goes, by who acted.

The worry about the released code's weights: once d on D_e sits at its 0.9 clip
the labelled expert weighs about 0.94, an unlabelled sample with d near 0.9
weighs up to 9, so misjudged unlabelled samples could outweigh the labelled
set. Whether they do is a question of data, answered here: for each DWBC
checkpoint, over every transition of its dataset, d under the final policy's
log pi, and the weight the method gives it (``learn.dwbc.policy_weights`` with the
checkpoint's own options: its cap and floor too), grouped into the labelled set and the unlabelled
episodes by their ``source`` (the episode marker: for the paper corpora, the
expert snapshot or ``random``). Beside them, how well the policy fits each
group (its deterministic action's squared error and log pi, in unit actions).

paper_bench adds this to every DWBC seed it trains (``weights_by_source``);
this command does it for checkpoints trained before, and with ``--record``
writes it into that part of ``paper.json``:

    python benchmarks/dwbc_weights.py --dataset out/corpora/hopper_expert_random_4.oilds CKPT [CKPT ...]
        [--record hopper/expert_random_4 [--variant NAME]]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from common import RESULTS, update_results
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.dataset import Dataset
from oil_nodes.learn.data import returns_and_terminations
from oil_nodes.learn.dwbc import Config, Discriminator, policy_weights, training_episodes, unlabelled_d

LABELLED = "labelled expert (D_e)"
LEFT_OUT = ", left out (failed)"


def groups_of(dataset: Dataset, exclude_failed: bool = False) -> dict[str, np.ndarray]:
    """Transition rows per group: the labelled episodes, then the unlabelled ones by source. Under
    ``exclude_failed`` the episodes DWBC left out (``learn.dwbc.training_episodes``) form groups of
    their own, marked ``LEFT_OUT``."""
    episodes = dataset.episodes
    left_out: set[int] = set()
    if exclude_failed:
        ids = np.arange(len(episodes))
        kept = training_episodes(ids, [e.label for e in episodes], *returns_and_terminations(episodes), exclude_failed=True)
        left_out = set(ids.tolist()) - set(np.concatenate(kept).tolist())
    rows: dict[str, list[np.ndarray]] = {}
    for i, e in enumerate(episodes):
        key = LABELLED if e.label == "expert" else f"unlabelled {e.source or '(no source)'}"
        rows.setdefault(key + (LEFT_OUT if i in left_out else ""), []).append(np.arange(e.start, e.stop))
    return {k: np.concatenate(v) for k, v in sorted(rows.items(), key=lambda kv: (LEFT_OUT in kv[0], kv[0] != LABELLED))}


@torch.no_grad()
def weights_by_source(dataset: Dataset, checkpoint: Checkpoint) -> dict[str, dict]:
    """Per group: transitions, mean d, the share of d >= 0.5, mean weight, the group's share
    of all unlabelled weight (the D_o rows trained on only), and the policy's fit there."""
    c = Config.from_dict(checkpoint.meta["config"])
    discriminator = Discriminator(**checkpoint.meta["discriminator_config"])
    discriminator.load_state_dict(checkpoint.discriminator_tensors())
    discriminator.eval()
    policy = checkpoint.policy.cpu().eval()
    obs = torch.as_tensor(checkpoint.normalizer.normalize(np.asarray(dataset.observations)), dtype=torch.float32)
    act = torch.as_tensor(checkpoint.scaler.to_unit(np.asarray(dataset.actions)), dtype=torch.float32)
    log_pi = policy.log_prob_per_dim(obs, act)
    d_e = discriminator(obs, act, log_pi)
    d_o = unlabelled_d(d_e, c)
    w_e, w_o = policy_weights(d_e, d_o, c)
    squared_error = ((policy.act(obs) - act) ** 2).mean(-1)
    log_pi = log_pi.sum(-1)
    groups = groups_of(dataset, c.exclude_failed)
    trained_on_o = [key for key in groups if not key.startswith(LABELLED) and LEFT_OUT not in key]
    unlabelled_total = float(sum(w_o[groups[key]].sum() for key in trained_on_o))
    out = {}
    for key, rows in groups.items():
        d, w = (d_e, w_e) if key.startswith(LABELLED) else (d_o, w_o)
        d, w = d[rows], w[rows]
        out[key] = {"transitions": int(rows.size), "d_mean": round(float(d.mean()), 4),
                    "d_at_least_half": round(float((d >= 0.5).float().mean()), 4),
                    "weight_mean": round(float(w.mean()), 4),
                    "action_mse": round(float(squared_error[rows].mean()), 5),
                    "log_pi_mean": round(float(log_pi[rows].mean()), 3)}
        if key in trained_on_o:
            out[key]["unlabelled_weight_share"] = round(float(w.sum()) / max(unlabelled_total, 1e-12), 4)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+", type=Path, help="DWBC checkpoints trained on --dataset")
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--record", metavar="TASK/CORPUS", help="write it into this part of --out, seed by seed")
    ap.add_argument("--variant", help="the part is this paper_bench variant's")
    ap.add_argument("--out", type=Path, default=RESULTS / "paper.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    dataset = Dataset.load(args.dataset)
    by_seed = {}
    for path in args.checkpoints:
        checkpoint = Checkpoint.load(path)
        if checkpoint.algorithm != "dwbc" or checkpoint.meta["dataset"]["sha256"] != dataset.sha256:
            ap.error(f"{path}: a {checkpoint.algorithm} checkpoint of dataset {checkpoint.meta['dataset']['path']}; "
                     f"this needs DWBC checkpoints trained on {args.dataset}")
        by_seed[int(checkpoint.meta["seed"])] = weights_by_source(dataset, checkpoint)
    if args.record:
        def change(doc: dict) -> None:
            row = doc["corpora"][args.record]
            part = (row["algorithms"] if args.variant is None else row["variants"][args.variant])["dwbc"]
            for seed in part["per_seed"]:
                if seed["seed"] in by_seed:
                    seed["weights_by_source"] = by_seed[seed["seed"]]

        update_results(args.out, change, {"benchmark": "paper", "corpora": {}})
    print(json.dumps({"benchmark": "dwbc_weights", "dataset": str(args.dataset), "seeds": by_seed}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
