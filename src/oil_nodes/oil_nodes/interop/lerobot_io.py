"""LeRobot v3 datasets written and read through LeRobot's own API (run in the interop venv).

    python lerobot_io.py export JOB.json     # an oil dataset's arrays -> a LeRobot v3 dataset
    python lerobot_io.py import JOB.json     # a LeRobot dataset -> plain arrays (arrays.py)

Runs as a script in .venv-lerobot (lerobot 0.4.4; scripts/setup.sh --interop)
and imports NumPy and LeRobot only. Written with ``LeRobotDataset.create``,
``add_frame``, ``save_episode`` and ``finalize``; read back with
``LeRobotDataset`` (the pyav video backend: torchcodec needs a system FFmpeg).

Features: ``observation.state`` and ``action`` (float32, with the spec's
names), ``next.reward`` (float32), ``next.done`` (the task ended the episode
at this step: oil's terminal; an episode cut by a time limit or the end of the
log has no done step), ``observation.images.<camera>`` (video, AV1 as LeRobot
encodes it by default, or PNG images). fps is the spec's rate, the task string
its description. Video codec: LeRobot's default, libsvtav1, or h264 for cameras
narrower than SVT-AV1 takes (the job says which). oil's per-episode label, return, outcome, source, seed and
bag become columns ``oil/...`` of LeRobot's episode table: they are added to
the episode metadata LeRobot's ``save_episode`` writes.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # local files only: never the Hub

import numpy as np

from arrays import ImportWriter, NpyRows, open_arrays, read_job, report_peak

EPISODE_FIELDS = ("label", "episode_return", "outcome", "source", "seed", "bag")
VIDEO_BACKEND = "pyav"


def features(job: dict) -> dict:
    out = {
        "observation.state": {"dtype": "float32", "shape": (len(job["observation_names"]),),
                              "names": job["observation_names"]},
        "action": {"dtype": "float32", "shape": (len(job["action_names"]),), "names": job["action_names"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    for c in job["cameras"]:
        if c["dtype"] != "uint8":
            raise SystemExit(f"camera {c['name']}: {c['dtype']} frames (depth); LeRobot stores 8-bit images only")
        h, w, _ = c["shape"]
        # Mono frames travel as 3 equal channels: LeRobot's images and videos are RGB.
        out[f"observation.images.{c['name']}"] = {"dtype": "video" if job["video"] else "image",
                                                  "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    return out


def export(job: dict) -> None:
    import lerobot.datasets.lerobot_dataset as lerobot_dataset
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    arrays = open_arrays(job)
    frames = {c["name"]: NpyRows(c["file"]) for c in job["cameras"]}
    out = Path(job["out"])
    feats = features(job)
    if not any(f["dtype"] == "image" for f in feats.values()):
        # save_episode embeds image bytes row by row (datasets.map, batched=False) whatever the features:
        # 2.7 ms a frame here, 45 minutes for a million. Without image features it changes nothing
        # (embed_table_storage only touches Image and Audio columns), so it is skipped.
        lerobot_dataset.embed_images = lambda ds: ds
    dataset = LeRobotDataset.create(repo_id=f"oil/{out.name.lstrip('.')}", fps=job["fps"], features=feats,
                                    root=out, robot_type=job["task"], use_videos=job["video"],
                                    vcodec=job["vcodec"] or "libsvtav1")
    # oil's episode fields go into the row LeRobot writes for each episode (meta/episodes/*.parquet).
    extra: dict = {}
    save_meta = dataset.meta.save_episode

    def save_with_oil_fields(index, length, tasks, stats, metadata):
        save_meta(index, length, tasks, stats, {**metadata, **extra})

    dataset.meta.save_episode = save_with_oil_fields
    task = job["description"]
    for e in job["episodes"]:
        s = slice(e["start"], e["start"] + e["length"])
        obs = np.asarray(arrays["observations"][s], np.float32)
        act = np.asarray(arrays["actions"][s], np.float32)
        rew = np.asarray(arrays["rewards"][s], np.float32)
        done = np.asarray(arrays["terminals"][s], bool)
        shots = {name: np.asarray(f[s]) for name, f in frames.items()}
        for i in range(e["length"]):
            frame = {"observation.state": obs[i], "action": act[i], "next.reward": rew[i:i + 1],
                     "next.done": done[i:i + 1], "task": task}
            for name, f in shots.items():
                frame[f"observation.images.{name}"] = f[i] if f.shape[-1] == 3 else np.repeat(f[i], 3, -1)
            dataset.add_frame(frame)
        extra = {f"oil/{k}": e[k] for k in EPISODE_FIELDS}
        dataset.save_episode()
    dataset.finalize()


def import_(job: dict) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(job["source"])
    dataset = LeRobotDataset(repo_id=f"oil/{root.name}", root=root, video_backend=VIDEO_BACKEND)
    meta = dataset.meta
    feats = meta.features
    for key in ("observation.state", "action"):
        if key not in feats:
            raise SystemExit(f"lerobot source {root}: no feature {key!r} (features: {sorted(feats)})")
    cameras = {}
    for c in job["cameras"]:
        key = f"observation.images.{c['name']}"
        if key not in feats:
            raise SystemExit(f"lerobot source {root}: no feature {key!r} for camera {c['name']} "
                             f"(its cameras: {meta.camera_keys})")
        cameras[c["name"]] = (tuple(c["shape"]), c["dtype"])
    table = dataset.hf_dataset.with_format("numpy")
    n_all = len(table)
    columns = {key: np.asarray(table[key]).reshape(n_all, -1) for key in ("observation.state", "action")}
    zeros = np.zeros(n_all)
    rewards = np.asarray(table["next.reward"]).reshape(-1) if "next.reward" in feats else zeros
    done = np.asarray(table["next.done"]).reshape(-1).astype(bool) if "next.done" in feats else zeros.astype(bool)
    writer = ImportWriter(job["out"], n_all, columns["observation.state"].shape[1], columns["action"].shape[1],
                          cameras)
    episodes = meta.episodes
    for ep in range(meta.total_episodes):
        row = episodes[ep]
        a, b = int(row["dataset_from_index"]), int(row["dataset_to_index"])
        shots = {}
        for name, (shape, _) in cameras.items():
            key = f"observation.images.{name}"
            # LeRobot's loader gives float CHW in [0, 1]; back to the oil frame's uint8 HWC.
            rgb = np.stack([np.rint(dataset[i][key].numpy().transpose(1, 2, 0) * 255) for i in range(a, b)])
            shots[name] = rgb.clip(0, 255).astype(np.uint8)[..., :shape[-1]]
        vectors = {"observations": columns["observation.state"][a:b], "actions": columns["action"][a:b],
                   "rewards": rewards[a:b], "terminals": done[a:b], "timeouts": np.zeros(b - a, bool)}
        fields = {k[len("oil/"):]: row[k] for k in row if k.startswith("oil/")}
        if job["label_field"] in row:  # a label column of a dataset oil did not write
            fields[job["label_field"]] = row[job["label_field"]]
        writer.add(vectors, shots, {k: (v.item() if hasattr(v, "item") else v) for k, v in fields.items()})
    names = meta.names
    writer.close({"fps": meta.fps, "observation_names": list(names.get("observation.state") or []) or None,
                  "action_names": list(names.get("action") or []) or None, "total_episodes": meta.total_episodes})


if __name__ == "__main__":
    what, job_path = sys.argv[1:3]
    {"export": export, "import": import_}[what](read_job(job_path))
    report_peak()
