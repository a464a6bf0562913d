"""Reads an exported dataset back with the library's own reader, in the interop venv, into an .npz
for the tests to compare (tests/unit/test_interop.py). NumPy and the library only.

    python interop_read.py lerobot DATASET_DIR OUT.npz
    python interop_read.py minari DATASETS_ROOT DATASET_ID OUT.npz   # minari.load_dataset
"""

import json
import os
import sys

import numpy as np


def lerobot(root, out):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id="oil/test", root=root, video_backend="pyav")
    items = [ds[i] for i in range(len(ds))]  # the loader, frame by frame, as a training loop reads it
    got = {key: np.stack([it[key].numpy() for it in items]) for key in items[0] if hasattr(items[0][key], "numpy")}
    eps = ds.meta.episodes
    oil = {k: list(eps[k]) for k in eps.column_names if k.startswith("oil/")}
    got.update(ep_from=np.array(eps["dataset_from_index"]), ep_to=np.array(eps["dataset_to_index"]),
               ep_length=np.array(eps["length"]))
    info = {"fps": ds.fps, "num_episodes": ds.num_episodes, "num_frames": ds.num_frames, "oil": oil,
            "video_keys": ds.meta.video_keys, "image_keys": ds.meta.image_keys, "names": ds.meta.names,
            "tasks": list(ds.meta.tasks.index), "codecs": {k: ds.meta.info["features"][k].get("info", {}).get(
                "video.codec") for k in ds.meta.video_keys}}
    np.savez(out, info=json.dumps(info), **{k.replace("/", "|"): v for k, v in got.items()})


def minari(root, dataset_id, out):
    os.environ["MINARI_DATASETS_PATH"] = root
    import minari

    ds = minari.load_dataset(dataset_id)
    eps = list(ds.iterate_episodes())
    obs = [e.observations["state"] if isinstance(e.observations, dict) else e.observations for e in eps]
    got = {"observations": np.concatenate([o[:-1] for o in obs]), "final": np.stack([o[-1] for o in obs]),
           "actions": np.concatenate([e.actions for e in eps]), "rewards": np.concatenate([e.rewards for e in eps]),
           "terminations": np.concatenate([e.terminations for e in eps]),
           "truncations": np.concatenate([e.truncations for e in eps]),
           "lengths": np.array([len(e) for e in eps]), "seeds": np.array([m.get("seed", -1) for m in
                                                                          ds.storage.get_episode_metadata(ds.episode_indices)])}
    space = ds.observation_space["state"] if hasattr(ds.observation_space, "spaces") else ds.observation_space
    got.update(obs_low=space.low, obs_high=space.high, act_low=ds.action_space.low, act_high=ds.action_space.high)
    options = [m.get("options", {}) for m in ds.storage.get_episode_metadata(ds.episode_indices)]
    info = {"total_episodes": ds.total_episodes, "total_steps": ds.total_steps, "options": options}
    np.savez(out, info=json.dumps(info), **got)


if __name__ == "__main__":
    {"lerobot": lerobot, "minari": minari}[sys.argv[1]](*sys.argv[2:])
