"""Minari datasets written and read through Minari's own API (run in the interop venv).

    python minari_io.py export JOB.json     # an oil dataset's arrays -> a Minari dataset
    python minari_io.py import JOB.json     # a Minari dataset -> plain arrays (arrays.py)

Runs as a script in .venv-lerobot (scripts/setup.sh --interop): Minari stores
its data with pyarrow (or h5py), which the main venv lacks. Imports NumPy,
gymnasium and Minari only.

Export: ``minari.create_dataset_from_buffers`` makes the dataset (Box spaces
from the spec's limits; a Dict space with each camera's frames when there are
cameras, stored raw, not JPEG), then the episodes are written one at a time
through the storage's ``update_episodes`` so memory holds one episode. The
dataset root is the job's output (MINARI_DATASETS_PATH), never ~/.minari.
Minari wants an episode's observations to end with the one after its last
step; an oil dataset has no such observation, so the last one is repeated
(the dataset's metadata says so, and import drops it). Per-episode label,
return, outcome, source and bag go in the episode's ``options``, its seed in
``seed``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from arrays import ImportWriter, NpyRows, open_arrays, read_job, report_peak

FINAL_OBSERVATION = "repeated"  # dataset metadata key oil_final_observation: what the extra observation is


def spaces(job: dict):
    import gymnasium as gym

    low = np.array(job["observation_low"], dtype=np.float64)
    high = np.array(job["observation_high"], dtype=np.float64)
    state = gym.spaces.Box(low, high, dtype=np.float64)
    action = gym.spaces.Box(np.array(job["action_low"], np.float64), np.array(job["action_high"], np.float64),
                            dtype=np.float64)
    if not job["cameras"]:
        return state, action
    cams = {c["name"]: gym.spaces.Box(0, np.iinfo(c["dtype"]).max, tuple(c["shape"]), dtype=np.dtype(c["dtype"]))
            for c in job["cameras"]}
    return gym.spaces.Dict({"state": state, **cams}), action


def export(job: dict) -> None:
    import minari
    from minari.data_collector import EpisodeBuffer

    os.environ["MINARI_DATASETS_PATH"] = job["out"]  # read by Minari at each call: nothing under ~/.minari
    arrays = open_arrays(job)
    frames = {c["name"]: NpyRows(c["file"]) for c in job["cameras"]}
    observation_space, action_space = spaces(job)
    dataset = minari.create_dataset_from_buffers(
        job["dataset_id"], [], observation_space=observation_space, action_space=action_space,
        algorithm_name="oil", description=job["description"], data_format="arrow", jpeg_encoding=False)

    def with_final(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a, a[-1:]])

    def episodes():
        for e in job["episodes"]:
            s = slice(e["start"], e["start"] + e["length"])
            obs = with_final(np.asarray(arrays["observations"][s]))
            if frames:
                obs = {"state": obs, **{name: with_final(np.asarray(f[s])) for name, f in frames.items()}}
            yield EpisodeBuffer(
                id=e["index"], seed=e["seed"] if e["seed"] >= 0 else None, observations=obs,
                actions=np.asarray(arrays["actions"][s]), rewards=np.asarray(arrays["rewards"][s]),
                terminations=np.asarray(arrays["terminals"][s]), truncations=np.asarray(arrays["timeouts"][s]),
                options={k: e[k] for k in ("label", "episode_return", "outcome", "source", "bag")})

    dataset.storage.update_episodes(episodes())
    dataset.storage.update_metadata({"oil_final_observation": FINAL_OBSERVATION, "oil_task": job["task"],
                                     "oil_rate_hz": job["fps"], "oil_observation_names": job["observation_names"],
                                     "oil_action_names": job["action_names"], "oil_spec": job["spec_yaml"]})


def data_path(source: Path) -> Path:
    """A Minari dataset's data directory from its root (MINARI_DATASETS_PATH with one dataset), its own
    directory, or the data directory."""
    for candidate in (source, source / "data"):
        if (candidate / "metadata.json").is_file():
            return candidate
    found = sorted(p.parent for p in source.glob("**/data/metadata.json"))
    if len(found) != 1:
        raise SystemExit(f"minari source {source}: {len(found)} Minari datasets under it "
                         f"({', '.join(map(str, found)) or 'none'}); give one dataset's directory")
    return found[0]


def import_(job: dict) -> None:
    from minari import MinariDataset

    dataset = MinariDataset(data_path(Path(job["source"])))
    meta = dataset.storage.metadata
    obs_space = dataset.observation_space
    state_space = obs_space["state"] if hasattr(obs_space, "spaces") and isinstance(obs_space.spaces, dict) else obs_space
    cameras = {name: (tuple(s.shape), s.dtype.name) for name, s in getattr(obs_space, "spaces", {}).items()
               if isinstance(obs_space.spaces, dict) and name != "state"}
    writer = ImportWriter(job["out"], int(dataset.total_steps), int(np.prod(state_space.shape)),
                          int(np.prod(dataset.action_space.shape)), cameras)
    # The extra observation after the last step: oil's own exports repeat the last; any other
    # Minari dataset holds the true next observation, which an oil dataset has no row for.
    for ep, fields in zip(dataset.iterate_episodes(), dataset.storage.get_episode_metadata(dataset.episode_indices)):
        obs = ep.observations
        state = obs["state"] if isinstance(obs, dict) else obs
        n = len(ep.rewards)
        vectors = {"observations": np.asarray(state)[:n].reshape(n, -1), "actions": np.asarray(ep.actions).reshape(n, -1),
                   "rewards": ep.rewards, "terminals": ep.terminations, "timeouts": ep.truncations}
        frames = {name: np.asarray(obs[name])[:n] for name in cameras}
        fields = {**fields.get("options", {}), **({"seed": fields["seed"]} if "seed" in fields else {})}
        writer.add(vectors, frames, fields)
    writer.close({"fps": meta.get("oil_rate_hz"), "task": meta.get("oil_task"),
                  "observation_names": meta.get("oil_observation_names"),
                  "action_names": meta.get("oil_action_names"), "dataset_id": meta.get("dataset_id")})


if __name__ == "__main__":
    what, job_path = sys.argv[1:3]
    {"export": export, "import": import_}[what](read_job(job_path))
    report_peak()
