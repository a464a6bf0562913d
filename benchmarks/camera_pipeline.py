#!/usr/bin/env python3
"""The camera task's target: a policy on pixels and joints against one on the state with the
target in the vector, trained on the same corpus, both served over ROS.

1. Record reacher_camera's mixed corpus over DDS (``collect``: sim_bridge renders the top
   camera, 84x84 JPEG; the bags also hold ``/target``, which the demonstrators read),
   ``--scale`` times the bundled plan, into ``<out>/bags``. ``--bags DIR`` takes recorded ones.
2. Ingest it twice: through reacher_camera's spec with the camera at ``--size`` pixels
   (``camera.preprocess`` resizes the 84x84 frames, as policy_server then does live), and
   through reacher.yaml (joints and the target point, no camera).
3. Train BC on the expert-labelled episodes and DWBC on the whole corpus, on each dataset,
   every seed of ``--seeds`` batched.
4. Serve every checkpoint through ``policy_server`` against ``sim_bridge`` (task
   reacher_camera, lock-step), ``--episodes`` held-out seeds each.
5. Per algorithm: the pixel policy's normalized score over the state policy's (target 0.9).

Writes benchmarks/results/camera_pipeline.json and prints it as one JSON line.

    python benchmarks/camera_pipeline.py [--quick] [--scale 5] [--size 32] [--steps 5000] [--seeds 0 1 2]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from common import RESULTS as RESULTS_DIR, closed_loop, emit, ros_environment
from oil_nodes.ingest import ingest
from oil_nodes.nodes.collect import collect
from oil_nodes.sim.corpora import plan
from oil_nodes.sim.tasks import config_path
from oil_nodes.train import train

TASK = "reacher_camera"
REPO = Path(__file__).resolve().parent.parent
RESULTS = RESULTS_DIR / "camera_pipeline.json"
EVAL_SEED0 = 7000  # held out: apart from the corpora's seeds
TARGET = 0.9
ALGORITHMS = (("bc_expert", "BC-expert"), ("dwbc", "DWBC"))  # (algorithm, label)


def say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def camera_spec(out: Path, size: int) -> Path:
    """reacher_camera's spec with its camera at size x size."""
    doc = yaml.safe_load(config_path(TASK).read_text())
    for item in doc["observation"]:
        if "image" in item:
            item["image"].update(height=size, width=size)
    path = out / f"{TASK}_{size}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="scale 1, tiny budgets, one seed, 3 episodes")
    ap.add_argument("--scale", type=int, default=5)
    ap.add_argument("--bags", type=Path, help="a recorded corpus (<task>_mixed_mcap) instead of recording")
    ap.add_argument("--size", type=int, default=32, help="the camera's height and width for the pixel policy")
    ap.add_argument("--steps", type=int, default=5000, help="gradient steps of every run")
    # 0: shifting the image moves the target against the joint angles, which are not shifted
    # (DrQ shifts a pixels-only input). With the old 9 mm target it made little odds (76-79 at
    # 2, 77-79 at 0); the 2 cm marker is what lifted the pixel policies to 85-91.
    ap.add_argument("--shift-pad", type=int, default=0, help="random-shift augmentation, pixels (the learners' default: 4)")
    ap.add_argument("--encoder-channels", type=int, nargs="+", default=[16, 16, 16],
                    help="the pixel policy's conv widths (the learners' default: 32 32 32)")
    ap.add_argument("--keypoints", type=int, default=16, help="spatial-softmax keypoints (default 32)")
    ap.add_argument("--pixel-batch", type=int, default=64, help="the pixel policy's batch size (the state's: 256)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=20, help="closed-loop episodes per checkpoint")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "camera")
    ap.add_argument("--results", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    if args.quick:
        args.scale, args.steps, args.seeds, args.episodes = 1, 50, [0], 3
    ros_environment()
    t0 = time.perf_counter()
    (args.out / "logs").mkdir(parents=True, exist_ok=True)
    name = f"{TASK}_mixed"
    if args.bags is None:
        say(f"recording {name} (scale {args.scale}) over DDS")
        collect(TASK, plan(TASK, "mixed", args.scale), args.out / "bags", name, ("mcap",), log=say)
        bag = args.out / "bags" / f"{name}_mcap"
    else:
        bag = args.bags / f"{name}_mcap"
    datasets = {"pixels": args.out / "pixels.oilds", "state": args.out / "state.oilds"}
    ingest([bag], camera_spec(args.out, args.size), datasets["pixels"])
    ingest([bag], config_path("reacher"), datasets["state"])
    checkpoints, train_s = {kind: {} for kind in datasets}, {}  # kind -> {label: checkpoint}
    for algorithm, label in ALGORITHMS:
        for kind, dataset in datasets.items():
            config = {"steps": args.steps}
            if kind == "pixels":  # a CPU budget: a quarter of the batch and half the widths of the defaults
                config.update(shift_pad=args.shift_pad, encoder_channels=args.encoder_channels,
                              encoder_keypoints=args.keypoints, batch_size=args.pixel_batch)
            say(f"training {label} on {kind}, seeds {args.seeds}")
            t = time.perf_counter()
            result = train(dataset, algorithm, args.out / "policies" / f"{algorithm}_{kind}.safetensors", config,
                           seeds=args.seeds)
            train_s[f"{label} {kind}"] = round(time.perf_counter() - t, 1)
            for seed, checkpoint in zip(result["seeds"], result["checkpoints"]):
                checkpoints[kind][f"{label} {kind} seed {seed}"] = str(checkpoint)
    say(f"closed loop over ROS, {args.episodes} held-out seeds per checkpoint")
    scores = {}
    for by_label in checkpoints.values():  # a policy server per observation layout: it swaps only like for like
        scores.update(closed_loop(TASK, by_label, args.episodes, args.out / "logs", EVAL_SEED0, say))
    algorithms = {}
    for _, label in ALGORITHMS:
        row = {}
        for kind in datasets:
            per_seed = [scores[f"{label} {kind} seed {s}"]["normalized"] for s in args.seeds]
            row[kind] = {"normalized_mean": round(float(np.mean(per_seed)), 1),
                         "normalized_std": round(float(np.std(per_seed)), 1), "per_seed": per_seed}
        row["pixels_over_state"] = round(row["pixels"]["normalized_mean"] / row["state"]["normalized_mean"], 3)
        algorithms[label] = row
    record = {"benchmark": "camera_pipeline", "task": TASK, "quick": args.quick, "scale": args.scale,
              "camera_size": args.size, "steps": args.steps, "seeds": args.seeds,
              "pixel_config": {"shift_pad": args.shift_pad, "encoder_channels": args.encoder_channels,
                               "encoder_keypoints": args.keypoints, "batch_size": args.pixel_batch},
              "episodes": args.episodes, "target_pixels_over_state": TARGET, "algorithms": algorithms,
              "train_s": train_s, "checkpoints": scores, "wall_s": round(time.perf_counter() - t0, 1)}
    emit(record, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
