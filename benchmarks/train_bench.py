#!/usr/bin/env python3
"""Training throughput: ms per gradient step per seed, against a plain PyTorch loop and the arithmetic floor.

On the bundled reacher_mixed corpus (ingested from bags/), in one process and
with torch's threads as training uses them (oil_nodes.learn's default, one
per process; OIL_TORCH_THREADS overrides), it measures:

  * BC, DWBC and COIL (its curriculum phase: BC steps on the picked
    trajectories plus the stage selections) with K = 1, 5 and 10 seeds in one
    batched run: milliseconds per gradient step per seed;
  * the anchor: a plain PyTorch loop of the same BC network (nn.Linear,
    torch.optim.Adam, the tanh-Gaussian NLL, torch.randint minibatches);
  * the arithmetic floor: the step's matmul FLOPs (forward and backward of
    every layer, counted from the shapes) divided by the GFLOP/s a matmul
    probe of the step's own shapes reaches here.

Timings are medians over rounds that interleave the cases, so a busy
neighbour slows all of them alike; the figures to compare are the ratios
within one run (``ratios``), not the absolute times across runs. With a
GPU, the same is measured on it (``cuda``).

Images (``images``): BC and DWBC with one RGB camera of 84x84 and of 128x128
beside a 4-value vector (the default encoder: 3x3 convolutions of 32, 32, 32,
32 keypoints; random shift 4), batch 256, one seed: ms per gradient step,
frames read from the memory-mapped dataset as training does.

Writes benchmarks/results/train.json (printed as one JSON line).

    python benchmarks/train_bench.py [--quick] [--out PATH] [--only-images]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch import nn

from common import RESULTS, emit
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest
from oil_nodes.learn import bc, coil, dwbc
from oil_nodes.sim.tasks import config_path

REPO = Path(__file__).resolve().parents[1]
HIDDEN = (256, 256)
BATCH = 256
ALGOS = {
    "bc": (bc.BC, {"steps": 10 ** 9}),
    "dwbc": (dwbc.DWBC, {"steps": 10 ** 9}),
    "coil": (coil.COIL, {"pretrain_steps": 0}),  # the curriculum: stages of L x N = 200 steps
}


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_algorithm(cls, config: dict, dataset: Dataset, seeds: int, steps: int, device: torch.device) -> tuple[float, float]:
    """(wall, CPU) ms per gradient step per seed, over ``steps`` steps after a warm-up."""
    algo = cls(dataset, {**config, "log_every": 10 ** 9}, device=str(device), seeds=list(range(seeds)))
    warm = max(5, steps // 5)
    algo.run(should_stop=lambda: algo.state["step"] >= warm)
    sync(device)
    t0, c0 = time.perf_counter(), time.process_time()
    algo.run(should_stop=lambda: algo.state["step"] >= warm + steps)
    sync(device)
    n = max(1, algo.state["step"] - warm) * seeds
    return 1000.0 * (time.perf_counter() - t0) / n, 1000.0 * (time.process_time() - c0) / n


class PlainPolicy(nn.Module):
    """The BC network written the plain way (the anchor)."""

    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(obs_dim, HIDDEN[0]), nn.ReLU(), nn.Linear(HIDDEN[0], HIDDEN[1]), nn.ReLU())
        self.mu = nn.Linear(HIDDEN[1], act_dim)
        self.log_std = nn.Linear(HIDDEN[1], act_dim)

    def nll(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        h = self.body(obs)
        mu, log_std = self.mu(h).clamp(-9, 9), self.log_std(h).clamp(-5, 2)
        x = torch.atanh(act.clamp(-1 + 1e-7, 1 - 1e-7))
        log_normal = -0.5 * ((x - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        log_det = 2 * (math.log(2) - x - nn.functional.softplus(-2 * x))
        return -(log_normal - log_det).sum(-1).mean()


def time_plain_loop(dataset: Dataset, steps: int, device: torch.device) -> tuple[float, float]:
    algo = bc.BC(dataset, {"steps": 0}, device=str(device))  # for the same normalised tensors
    obs, act = algo.data.obs, algo.data.act
    torch.manual_seed(0)
    policy = PlainPolicy(obs.shape[1], act.shape[1]).to(device)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-4)
    g = torch.Generator(device=device).manual_seed(0)

    def step() -> None:
        pick = torch.randint(obs.shape[0], (BATCH,), generator=g, device=device)
        loss = policy.nll(obs[pick], act[pick])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(max(5, steps // 5)):
        step()
    sync(device)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        step()
    sync(device)
    return 1000.0 * (time.perf_counter() - t0) / steps, 1000.0 * (time.process_time() - c0) / steps


def layer_shapes(obs_dim: int, act_dim: int) -> dict[str, list[tuple[int, int]]]:
    """(in, out) of every linear layer of the policy and of DWBC's discriminator."""
    policy = [(obs_dim, HIDDEN[0]), (HIDDEN[0], HIDDEN[1]), (HIDDEN[1], act_dim), (HIDDEN[1], act_dim)]
    disc = [(obs_dim + act_dim, 128), (act_dim, 128), (256, 256), (256, 1)]
    return {"policy": policy, "discriminator": disc}


def pass_flops(shapes: list[tuple[int, int]], rows: int, backward: bool) -> float:
    """Matmul FLOPs of a forward pass over ``rows`` inputs (and of the backward
    pass: weight gradients for every layer, input gradients for all but the
    first, whose input is data)."""
    forward = sum(2.0 * rows * i * o for i, o in shapes)
    if not backward:
        return forward
    weight_grads = forward
    input_grads = sum(2.0 * rows * i * o for i, o in shapes[1:])
    return forward + weight_grads + input_grads


def step_flops(obs_dim: int, act_dim: int, d_update_every: int) -> dict[str, float]:
    s = layer_shapes(obs_dim, act_dim)
    bc_step = pass_flops(s["policy"], BATCH, True)
    dwbc_step = (pass_flops(s["policy"], 2 * BATCH, True) + pass_flops(s["discriminator"], 2 * BATCH, False)
                 + (pass_flops(s["discriminator"], 2 * BATCH, True) - pass_flops(s["discriminator"], 2 * BATCH, False))
                 / d_update_every)
    return {"bc": bc_step, "coil": bc_step, "dwbc": dwbc_step}


def matmul_probe(device: torch.device, seconds: float) -> float:
    """GFLOP/s of the step's dominant matmul: [256 x 256] @ [256 x 256] (the hidden layer and its
    two gradients), best of several timed bursts (CPU time on the CPU: the speed while it runs)."""
    a = torch.randn(BATCH, HIDDEN[0], device=device)
    b = torch.randn(HIDDEN[0], HIDDEN[1], device=device)
    out = torch.empty(BATCH, HIDDEN[1], device=device)
    flops = 2.0 * BATCH * HIDDEN[0] * HIDDEN[1]
    best = 0.0
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        n = 50
        clock = time.perf_counter if device.type == "cuda" else time.process_time
        sync(device)
        t0 = clock()
        for _ in range(n):
            torch.mm(a, b, out=out)
        sync(device)
        best = max(best, n * flops / max(clock() - t0, 1e-9) / 1e9)
    return best


def measure(dataset: Dataset, device: torch.device, seed_counts: list[int], steps: int, rounds: int) -> dict:
    spec = dataset.spec
    d_every = dwbc.Config().d_update_every
    flops = step_flops(spec.obs_dim, spec.action_dim, d_every)
    gflops = matmul_probe(device, 1.0 if steps < 100 else 3.0)
    floor_ms = {name: 1000.0 * f / (gflops * 1e9) for name, f in flops.items()}
    walls: dict[str, dict[int, list[float]]] = {name: {k: [] for k in seed_counts} for name in ALGOS}
    cpus: dict[str, dict[int, list[float]]] = {name: {k: [] for k in seed_counts} for name in ALGOS}
    plain_wall: list[float] = []
    plain_cpu: list[float] = []
    for r in range(rounds):  # interleaved, so that load from elsewhere falls on every case alike
        w, c = time_plain_loop(dataset, steps, device)
        plain_wall.append(w)
        plain_cpu.append(c)
        for name, (cls, config) in ALGOS.items():
            for k in seed_counts:
                w, c = time_algorithm(cls, config, dataset, k, steps, device)
                walls[name][k].append(w)
                cpus[name][k].append(c)
        print(f"  {device.type} round {r + 1}/{rounds} (wall/cpu ms per seed-step): plain {plain_wall[-1]:.2f}/"
              f"{plain_cpu[-1]:.2f}, " + ", ".join(f"{n} K={k} {walls[n][k][-1]:.2f}/{cpus[n][k][-1]:.2f}"
                                                   for n in ALGOS for k in seed_counts), file=sys.stderr, flush=True)
    med = statistics.median
    wall = {name: {k: med(v) for k, v in by_k.items()} for name, by_k in walls.items()}
    cpu = {name: {k: med(v) for k, v in by_k.items()} for name, by_k in cpus.items()}
    plain_w, plain_c = med(plain_wall), med(plain_cpu)
    algorithms = {}
    for name in ALGOS:
        algorithms[name] = {str(k): {"ms_per_seed_step": round(wall[name][k], 3),
                                     "cpu_ms_per_seed_step": round(cpu[name][k], 3),
                                     "over_floor": round(wall[name][k] / floor_ms[name], 2),
                                     "cpu_over_floor": round(cpu[name][k] / floor_ms[name], 2),
                                     "over_plain_loop": round(wall[name][k] / plain_w, 3)} for k in seed_counts}
    ratios = {}
    for k in seed_counts:
        ratios[f"dwbc_over_bc_K{k}"] = round(wall["dwbc"][k] / wall["bc"][k], 3)
        ratios[f"cpu_dwbc_over_bc_K{k}"] = round(cpu["dwbc"][k] / cpu["bc"][k], 3)
    for k in seed_counts[1:]:
        ratios[f"bc_K{k}_over_K1"] = round(wall["bc"][k] / wall["bc"][1], 3)
        ratios[f"cpu_bc_K{k}_over_K1"] = round(cpu["bc"][k] / cpu["bc"][1], 3)
    ratios["bc_K1_over_plain_loop"] = round(wall["bc"][1] / plain_w, 3)
    ratios["cpu_bc_K1_over_plain_loop"] = round(cpu["bc"][1] / plain_c, 3)
    ratios["floor_dwbc_over_bc"] = round(floor_ms["dwbc"] / floor_ms["bc"], 3)
    return {"matmul_gflops": round(gflops, 1), "step_gflop": {n: round(f / 1e9, 4) for n, f in flops.items()},
            "floor_ms_per_seed_step": {n: round(v, 3) for n, v in floor_ms.items()},
            "plain_pytorch_bc_ms_per_step": round(plain_w, 3), "plain_pytorch_bc_cpu_ms_per_step": round(plain_c, 3),
            "algorithms": algorithms, "ratios": ratios,
            "wall_samples": {n: {str(k): [round(x, 3) for x in v] for k, v in by_k.items()} for n, by_k in walls.items()},
            "plain_wall_samples": [round(x, 3) for x in plain_wall]}


def image_dataset(path: Path, size: int, transitions: int = 2048) -> Dataset:
    """A dataset of 8 episodes with one ``size`` x ``size`` RGB camera (a moving disc) beside a 4-value vector."""
    import numpy as np

    from oil_nodes.dataset import EpisodeInfo, write_dataset
    from oil_nodes.spec import TaskSpec

    spec = TaskSpec.from_dict({
        "version": 1, "task": "image_bench", "rate_hz": 30,
        "observation": [{"topic": "/joint_states", "type": "sensor_msgs/msg/JointState", "joints": ["a", "b"],
                         "fields": ["position", "velocity"]},
                        {"image": {"name": "front", "topic": "/camera", "type": "sensor_msgs/msg/Image",
                                   "height": size, "width": size, "channels": "rgb"}}],
        "action": {"topic": "/cmd", "type": "std_msgs/msg/Float64MultiArray", "size": 2, "low": [-1, -1],
                   "high": [1, 1]},
        "episodes": {"from": "per_bag"}})
    rng = np.random.default_rng(0)
    n, episodes = transitions, 8
    y, x = np.mgrid[0:size, 0:size]
    centres = rng.uniform(0.2 * size, 0.8 * size, (n, 2))
    frames = np.empty((n, size, size, 3), np.uint8)
    for i, (cx, cy) in enumerate(centres):
        disc = (x - cx) ** 2 + (y - cy) ** 2 < (size / 10) ** 2
        frames[i] = np.where(disc[..., None], (240, 200, 40), (30, 60, 90))
    length = n // episodes
    arrays = dict(observations=rng.normal(size=(n, 4)), actions=np.tanh(centres / size - 0.5),
                  rewards=np.zeros(n), terminals=np.zeros(n, bool),
                  timeouts=np.tile(np.r_[np.zeros(length - 1, bool), True], episodes), stale=np.zeros(n, bool),
                  timestamps=np.arange(n, dtype=np.int64))
    eps = [EpisodeInfo(i, i * length, length, "expert" if i < 2 else "unlabelled", 0.0, "truncated")
           for i in range(episodes)]
    write_dataset(path, spec, arrays, eps, frames={"front": frames})
    return Dataset.load(path)


def one_step(algo, name: str):
    """One gradient step of ``algo``: DWBC's iteration itself (its run() ends by scoring the
    whole dataset with the discriminator), BC's run() stopped after one step."""
    if name == "dwbc":
        return algo.train_step

    def bc_step() -> None:
        target = algo.state["step"] + 1
        algo.run(should_stop=lambda: algo.state["step"] >= target)

    return bc_step


def measure_images(work: Path, device: torch.device, steps: int, batch: int = BATCH) -> dict:
    """ms per gradient step (one seed, batch 256) of BC and DWBC on 84x84 and 128x128 images."""
    out = {}
    for size in (84, 128):
        dataset = image_dataset(work / f"images_{size}.oilds", size, 2048 if batch == BATCH else 256)
        for name in ("bc", "dwbc"):
            cls, config = ALGOS[name]
            algo = cls(dataset, {**config, "log_every": 10 ** 9, "batch_size": batch}, device=str(device))
            step = one_step(algo, name)
            step()  # warm-up
            sync(device)
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(steps):
                step()
            sync(device)
            out[f"{name}_{size}x{size}"] = {"ms_per_step": round(1000.0 * (time.perf_counter() - t0) / steps, 1),
                                            "cpu_ms_per_step": round(1000.0 * (time.process_time() - c0) / steps, 1)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="K = 1 and 2, a few steps, one round (what the tests run)")
    ap.add_argument("--steps", type=int, default=300, help="timed gradient steps per case and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=RESULTS / "train.json")
    ap.add_argument("--only-images", action="store_true", help="only the image cases")
    args = ap.parse_args()
    # Quick (the tests): batch 32, one step, to see that it runs; the figures are the full run's.
    image_steps, image_batch = (1, 32) if args.quick else (20, BATCH)
    if args.only_images:
        work = Path(tempfile.mkdtemp(prefix="oil_train_bench_"))
        results = {"benchmark": "train", "quick": args.quick, "torch_threads": torch.get_num_threads(),
                   "load_average_1min": round(os.getloadavg()[0], 2), "batch_size": image_batch, "steps": image_steps,
                   "images": {"cpu": measure_images(work, torch.device("cpu"), image_steps, image_batch)}}
        if torch.cuda.is_available():
            results["images"]["cuda"] = measure_images(work, torch.device("cuda"), image_steps, image_batch)
        results["load_average_1min_after"] = round(os.getloadavg()[0], 2)
        import shutil

        shutil.rmtree(work, ignore_errors=True)
        emit(results, args.out.with_name("train_images.json") if args.out == RESULTS / "train.json" else args.out)
        return 0
    seed_counts = [1, 2] if args.quick else [1, 5, 10]
    steps, rounds = (20, 1) if args.quick else (args.steps, args.rounds)
    work = Path(tempfile.mkdtemp(prefix="oil_train_bench_"))
    path = work / "reacher_mixed.oilds"
    ingest([REPO / "bags" / "reacher_mixed_mcap"], config_path("reacher"), path)
    dataset = Dataset.load(path)
    results = {"benchmark": "train", "quick": args.quick, "dataset": "reacher_mixed",
               "conditions": {"torch": torch.__version__, "torch_threads": torch.get_num_threads(),
                              "cpu_count": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2),
                              "steps_per_case": steps, "rounds": rounds, "batch_size": BATCH, "hidden": list(HIDDEN),
                              "obs_dim": dataset.spec.obs_dim, "act_dim": dataset.spec.action_dim},
               "seed_counts": seed_counts, "cpu": measure(dataset, torch.device("cpu"), seed_counts, steps, rounds)}
    results["images"] = {"batch_size": image_batch, "steps": image_steps,
                         "cpu": measure_images(work, torch.device("cpu"), image_steps, image_batch)}
    if torch.cuda.is_available():
        results["cuda"] = measure(dataset, torch.device("cuda"), seed_counts, steps, rounds)
        results["images"]["cuda"] = measure_images(work, torch.device("cuda"), image_steps, image_batch)
        results["conditions"]["gpu"] = torch.cuda.get_device_name(0)
    results["conditions"]["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    emit(results, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
