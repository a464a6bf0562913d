"""LeRobot v3 export and import (oil_nodes.interop): the bundled reacher corpus exported, read back with
LeRobot's own ``LeRobotDataset`` (in the interop venv), every array compared, imported again and trained
on; a camera dataset made from a rosbag2 bag exports one video stream per camera, whose frames LeRobot's
loader returns at the right indices."""

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import CONFIG
from interop_helpers import python, reacher, read_back  # noqa: F401 (fixtures)
from oil_nodes import msgtypes
from oil_nodes.bagio import BagWriter
from oil_nodes.camera import compressed_fields, image_fields
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import ingest
from oil_nodes.interop import InteropError, export_dataset, import_dataset, video_codec
from oil_nodes.spec import TaskSpec
from oil_nodes.train import train


def f32(x):
    return np.asarray(x, np.float32)


def test_reacher_to_lerobot_and_back_then_trains(python, reacher, tmp_path):
    a, spec = reacher, reacher.spec
    out = export_dataset(a.path, "lerobot", tmp_path / "reacher_lerobot")
    got, info = read_back(python, tmp_path, "lerobot", out)
    assert (info["fps"], info["num_episodes"], info["num_frames"]) == (50, a.num_episodes, len(a)) == (50, 30, 1500)
    starts = np.array([e.start for e in a.episodes])
    np.testing.assert_array_equal(got["ep_from"], starts)
    np.testing.assert_array_equal(got["ep_to"], [e.stop for e in a.episodes])
    np.testing.assert_array_equal(got["episode_index"], np.repeat(np.arange(30), [e.length for e in a.episodes]))
    frame_index = np.arange(len(a)) - np.repeat(starts, [e.length for e in a.episodes])
    np.testing.assert_array_equal(got["frame_index"], frame_index)
    np.testing.assert_allclose(got["timestamp"], frame_index / 50, atol=1e-6)
    np.testing.assert_array_equal(got["observation.state"], f32(a.observations))  # float32, rounded once
    np.testing.assert_array_equal(got["action"], f32(a.actions))
    np.testing.assert_array_equal(got["next.reward"].reshape(-1), f32(a.rewards))
    np.testing.assert_array_equal(got["next.done"].reshape(-1), a.terminals)
    assert info["names"]["observation.state"] == spec.observation_names()
    assert info["names"]["action"] == spec.action.names()
    assert info["tasks"] == [spec.description.strip()]
    assert info["oil"]["oil/label"] == a.labels() and a.labels().count("expert") > 0
    np.testing.assert_allclose(info["oil"]["oil/episode_return"], a.returns(), rtol=0, atol=1e-12)
    assert info["oil"]["oil/seed"] == [e.seed for e in a.episodes]

    b = import_dataset(out, "lerobot", CONFIG / "reacher.yaml", tmp_path / "back.oilds")
    assert [(e.start, e.length, e.label, e.outcome, e.seed, e.bag) for e in b.episodes] == \
           [(e.start, e.length, e.label, e.outcome, e.seed, e.bag) for e in a.episodes]
    for name in ("observations", "actions", "rewards"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-6, atol=1e-6)
    for name in ("terminals", "timeouts"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name))

    result = train(b.path, "bc_expert", tmp_path / "p.safetensors", {"steps": 30, "log_every": 10})
    ck = Checkpoint.load(result["checkpoint"])
    assert result["finished"] and ck.meta["dataset"]["id"] == b.id and ck.spec == b.spec
    assert result["metrics"]["transitions"] == 100 and np.isfinite(result["metrics"]["losses"]["bc"])


# ---- a camera dataset from a bag -------------------------------------------------------------

CAMERA_SPEC = """
version: 1
task: camera_cart
rate_hz: 10
observation:
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [a]
  - image: {name: front, topic: /front, type: sensor_msgs/msg/Image, height: 32, width: 48, channels: rgb}
  - image: {name: side, topic: /side, type: sensor_msgs/msg/CompressedImage, height: 16, width: 32, channels: mono}
action:
  topic: /cmd
  type: std_msgs/msg/Float64MultiArray
  size: 1
  low: [-1]
  high: [1]
episodes: {from: per_bag}
"""
PERIOD_NS = 100_000_000


def scene(k, h, w):
    """Frame k: a bright square whose place and a background level that tell k apart."""
    img = np.full((h, w, 3), 30 + (k * 37) % 150, np.uint8)
    y, x = (k * 5) % (h - 8), (k * 7) % (w - 8)
    img[y:y + 8, x:x + 8] = (240, 120 + k % 100, 20)
    return img


def write_bag(path, steps, first):
    store = msgtypes.typestore()
    T = store.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    bag = BagWriter(path, "mcap", store)
    for topic, t in (("/joint_states", "sensor_msgs/msg/JointState"), ("/front", "sensor_msgs/msg/Image"),
                     ("/side", "sensor_msgs/msg/CompressedImage"), ("/cmd", "std_msgs/msg/Float64MultiArray")):
        bag.add_topic(topic, t)
    bag.open()
    for k in range(steps):
        ns = 1_000_000_000 + k * PERIOD_NS
        head = Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="")
        bag.write("/joint_states", ns, store.serialize_cdr(T["sensor_msgs/msg/JointState"](
            header=head, name=["a"], position=np.array([k], float), velocity=np.zeros(0), effort=np.zeros(0)),
            "sensor_msgs/msg/JointState"))
        cam = ns + 1_000_000
        raw = image_fields(scene(first + k, 32, 48), "rgb8")
        bag.write("/front", cam, store.serialize_cdr(T["sensor_msgs/msg/Image"](
            header=head, **{**raw, "data": np.frombuffer(raw["data"], np.uint8)}), "sensor_msgs/msg/Image"))
        png = compressed_fields(scene(first + k, 16, 32)[..., :1].repeat(3, -1), "png")
        bag.write("/side", cam, store.serialize_cdr(T["sensor_msgs/msg/CompressedImage"](
            header=head, format=png["format"], data=np.frombuffer(png["data"], np.uint8)),
            "sensor_msgs/msg/CompressedImage"))
        bag.write("/cmd", ns + 2_000_000, store.serialize_cdr(T["std_msgs/msg/Float64MultiArray"](
            layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0), data=np.array([0.1 * k])),
            "std_msgs/msg/Float64MultiArray"))
    bag.close()
    return path


def test_video_codec_follows_the_cameras():
    spec = TaskSpec.from_yaml(CAMERA_SPEC)
    assert video_codec(spec) == "libsvtav1"
    narrow = CAMERA_SPEC.replace("height: 16, width: 32", "height: 16, width: 24")
    assert video_codec(TaskSpec.from_yaml(narrow)) == "h264"  # SVT-AV1 dies on frames under 32 wide
    with pytest.raises(InteropError, match=r"camera side: 15x32 frames; LeRobot's video \(yuv420p\) needs even"):
        video_codec(TaskSpec.from_yaml(CAMERA_SPEC.replace("height: 16, width: 32", "height: 15, width: 32")))
    depth = CAMERA_SPEC.replace("width: 32, channels: mono", "width: 32, channels: depth")
    with pytest.raises(InteropError, match="camera side: depth frames"):
        video_codec(TaskSpec.from_yaml(depth))


def test_camera_dataset_exports_one_video_per_camera(python, tmp_path):
    spec = TaskSpec.from_yaml(CAMERA_SPEC)
    bags = [write_bag(tmp_path / f"bag{i}", 9 + 3 * i, 20 * i) for i in range(2)]
    ingest(bags, spec, tmp_path / "c.oilds")
    a = Dataset.load(tmp_path / "c.oilds")
    assert [e.length for e in a.episodes] == [9, 12]
    out = export_dataset(a.path, "lerobot", tmp_path / "c_lerobot")
    assert sorted(p.relative_to(out).parts[1] for p in out.glob("videos/*/*/*.mp4")) == \
           ["observation.images.front", "observation.images.side"]  # one stream per camera
    info = json.loads((out / "meta" / "info.json").read_text())
    assert {k: f["info"]["video.codec"] for k, f in info["features"].items() if f["dtype"] == "video"} == \
           {"observation.images.front": "av1", "observation.images.side": "av1"}  # LeRobot's default codec
    assert (info["total_frames"], info["total_episodes"], info["fps"]) == (21, 2, 10)
    # Import reads every frame through LeRobot's loader (LeRobotDataset[i], decoding the video).
    v = import_dataset(out, "lerobot", spec, tmp_path / "video.oilds")
    assert [e.length for e in v.episodes] == [9, 12]
    for name in ("front", "side"):
        mine, theirs = np.asarray(a.frames(name), float), np.asarray(v.frames(name), float)
        error = np.abs(theirs[:, None] - mine[None]).mean(axis=(2, 3, 4))  # [loaded frame, oil frame]
        # Each frame LeRobot's loader returns is nearest to the oil frame at its index ...
        np.testing.assert_array_equal(error.argmin(1), np.arange(len(a)))
        # ... within the video's loss: mean error under 10 of 255 levels per frame (AV1 at LeRobot's crf 30
        # and 2-frame GOP; these small frames' sharp square edges measured up to 6.8, most frames under 3).
        assert error.diagonal().max() < 10, (name, error.diagonal())
        assert error.diagonal().mean() < 5, (name, error.diagonal())
    # As PNG images instead of video, through the command: the frames come back exactly.
    run = subprocess.run([sys.executable, "-m", "oil_nodes.nodes.export", str(a.path), "--format", "lerobot",
                          "--images", "-o", str(tmp_path / "c_images")], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    b = import_dataset(tmp_path / "c_images", "lerobot", spec, tmp_path / "back.oilds")
    for name in ("front", "side"):
        np.testing.assert_array_equal(np.asarray(b.frames(name)), np.asarray(a.frames(name)))
    assert [e.length for e in b.episodes] == [9, 12]
