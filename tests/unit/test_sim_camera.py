"""The camera task (reacher_camera): its spec, its offscreen frames, its privileged demonstrators."""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np
import pytest

from oil_nodes.sim import evaluate, make_demonstrator, make_task
from oil_nodes.sim.render import FrameRenderer
from oil_nodes.sim.tasks import TASKS, expert_config

SEEDS = range(1000, 1010)  # held out from the reference seeds 0..99, as in test_sim.py


@pytest.fixture(scope="module")
def task():
    t = make_task("reacher_camera")
    yield t
    t.close()


def red_centroid(frame: np.ndarray) -> np.ndarray:
    """Pixel (column, row) of the target: the only red thing in the scene."""
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    rows, cols = np.nonzero((r > 80) & (r > 2 * g) & (r > 2 * b))
    assert rows.size >= 2, "no target in the frame"
    return np.array([cols.mean(), rows.mean()])


def test_the_vector_leaves_the_target_out_and_the_camera_is_a_key_of_its_own(task):
    spec = task.spec
    assert spec.obs_dim == 4 and not any("target" in n for n in spec.observation_names())
    (cam,) = task.cameras
    assert (cam.name, cam.shape, cam.dtype, cam.rate_hz) == ("top", (84, 84, 3), np.uint8, 25.0)
    assert task.camera_every(cam) == 2
    assert "/target" in task.latest_messages()  # still published: the privileged expert reads it
    assert expert_config("reacher_camera").name == "reacher.yaml"


def test_the_frame_shows_the_target_where_it_is(task):
    """Over ten episodes the target's pixel position is one affine map of its world position,
    to a pixel: the camera sees the target, and nothing else is red."""
    pixels, world = [], []
    for seed in SEEDS:
        task.reset(seed)
        frame = task.render(task.cameras[0])
        assert frame.shape == (84, 84, 3) and frame.dtype == np.uint8
        pixels.append(red_centroid(frame))
        world.append(task.data.body("target").xpos[:2].copy())
    world_1 = np.hstack([np.array(world), np.ones((len(world), 1))])
    fit, *_ = np.linalg.lstsq(world_1, np.array(pixels), rcond=None)
    residual = np.abs(world_1 @ fit - np.array(pixels)).max()
    assert residual < 1.0, residual
    # The scale: 84 pixels span 2 * 0.56 m * tan(22.5 deg) = 0.464 m.
    assert np.allclose(np.abs(np.linalg.det(fit[:2])) ** 0.5, 84 / 0.464, rtol=0.05)


def test_frames_follow_the_arm_and_repeat_bit_for_bit(task):
    cam = task.cameras[0]
    task.reset(1003)
    first = task.render(cam)
    for _ in range(10):
        task.step(np.array([1.0, -1.0]))
    moved = task.render(cam)
    assert (first != moved).any(axis=2).sum() > 20  # the arm swung
    assert np.array_equal(red_centroid(first), red_centroid(moved))  # the target did not
    task.reset(1003)
    assert np.array_equal(task.render(cam), first)


def test_render_from_another_thread_and_other_channels(task):
    """A node renders from timer and action threads: the GL context stays on the renderer's own."""
    cam = task.cameras[0]
    task.reset(1001)
    out = {}
    worker = threading.Thread(target=lambda: out.setdefault("rgb", task.render(cam)))
    worker.start()
    worker.join(30)
    assert np.array_equal(out["rgb"], task.render(cam))
    mono = task.render(replace(cam, channels="mono"))
    assert mono.shape == (84, 84, 1) and mono.dtype == np.uint8
    depth = task.render(replace(cam, channels="depth", height=32, width=32))
    assert depth.shape == (32, 32, 1) and depth.dtype == np.uint16
    # Straight down from 0.56 m: the floor (z = 0) at 560 mm in the middle, the arm (z = 0.01) nearer.
    assert 540 <= int(np.median(depth)) <= 580


def test_unknown_camera_and_too_fast_a_camera_are_refused(task, tmp_path):
    with pytest.raises(KeyError, match="no camera 'side'"):
        task.render(replace(task.cameras[0], name="side"))
    with pytest.raises(ValueError, match="channels 'ir'"):
        FrameRenderer(task.model, task.data, TASKS["reacher_camera"].cameras).render("top", 8, 8, "ir")
    text = expert_config("reacher_camera").with_name("reacher_camera.yaml").read_text()
    fast = tmp_path / "fast.yaml"
    fast.write_text(text.replace("rate_hz: 25", "rate_hz: 100"))
    with pytest.raises(ValueError, match="above the control rate"):
        make_task("reacher_camera", fast)
    other = tmp_path / "other.yaml"
    other.write_text(text.replace("name: top", "name: side"))
    with pytest.raises(ValueError, match="camera 'side' is not one of the task's cameras"):
        make_task("reacher_camera", other)


def test_privileged_expert_and_graded_levels(task):
    expert = evaluate(task, make_demonstrator("reacher_camera", "expert"), SEEDS).normalized_score
    assert expert >= 95
    for level in ("biased", "delayed", "noisy", "random"):
        score = evaluate(task, make_demonstrator("reacher_camera", level), SEEDS).normalized_score
        assert score < expert - 5, (level, score)


@pytest.mark.parametrize("corpus", ["mixed", "history"])
def test_bundled_camera_bags_hold_the_collectors_episodes_and_their_pictures(tmp_path, corpus):
    """`make bags`' camera corpora: both storages give the logged episodes and the same frames,
    each first frame is the picture of its seed, and the same bag read with reacher.yaml gives
    its target (the state baseline)."""
    import json

    from conftest import CONFIG, REPO
    from oil_nodes.dataset import Dataset
    from oil_nodes.ingest import ingest

    name = f"reacher_camera_{corpus}"
    manifest = json.loads((REPO / "bags" / f"{name}.json").read_text())["episodes"]
    ds = {}
    for storage in ("mcap", "db3"):
        ingest([REPO / "bags" / f"{name}_{storage}"], CONFIG / "reacher_camera.yaml", tmp_path / f"{storage}.oilds")
        ds[storage] = Dataset.load(tmp_path / f"{storage}.oilds")
        assert [e.seed for e in ds[storage].episodes] == [m["seed"] for m in manifest]
        np.testing.assert_allclose(ds[storage].returns(), [m["return"] for m in manifest], rtol=0, atol=1e-9)
    assert np.array_equal(np.asarray(ds["mcap"].frames("top")), np.asarray(ds["db3"].frames("top")))
    ingest([REPO / "bags" / f"{name}_mcap"], CONFIG / "reacher.yaml", tmp_path / "state.oilds")
    state = Dataset.load(tmp_path / "state.oilds")
    assert len(state) == len(ds["mcap"]) and state.spec.obs_dim == 6
    frames = np.asarray(ds["mcap"].frames("top"))
    sim = make_task("reacher_camera")
    for e in state.episodes:  # each episode's first step: the picture and the target of its seed
        sim.reset(e.seed)
        assert np.abs(sim.render(sim.cameras[0]).astype(int) - frames[e.start].astype(int)).mean() < 3  # JPEG
        np.testing.assert_allclose(state.observations[e.start, 4:6], sim.data.body("target").xpos[:2], atol=1e-12)
    sim.close()


@pytest.mark.parametrize("channels, compressed", [("rgb", False), ("mono", True), ("depth", False), ("depth", True)])
def test_sim_bridge_messages_decode_to_the_rendered_frame(task, channels, compressed):
    """What sim_bridge publishes for each kind of camera (simmsgs.camera_messages) decodes, through the
    preprocessing ingest and policy_server use, to the frame rendered: exactly where lossless (raw, PNG)."""
    from oil_nodes.camera import preprocess
    from oil_nodes.nodes.rosmsg import time_msg
    from oil_nodes.nodes.simmsgs import camera_messages, camera_topics

    base = task.cameras[0]
    topic = "/camera/top/image_raw" + ("/compressed" if compressed else "")
    cam = replace(base, channels=channels, topic=topic,
                  type="sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image")
    sim = make_task("reacher_camera", replace(task.spec, cameras=(cam,)))
    sim.reset(1002)
    out = dict(camera_messages(sim, time_msg(5)))
    assert set(out) == set(camera_topics(cam)) == ({topic, "/camera/top/image_raw"} if compressed else {topic})
    frame = sim.render(cam)
    for name, msg in out.items():
        raw = name == "/camera/top/image_raw"
        got = preprocess(cam if not raw else replace(cam, topic=name, type="sensor_msgs/msg/Image"), msg)
        assert got.shape == cam.shape and got.dtype == cam.dtype and msg.header.stamp.nanosec == 5
        if raw or channels == "depth":  # raw, or PNG: lossless
            assert np.array_equal(got, frame), name
        else:
            assert np.abs(got.astype(int) - frame.astype(int)).mean() < 3
    sim.step(np.zeros(2))  # an odd step of a 25 Hz camera in a 50 Hz task: no frame due
    assert camera_messages(sim, time_msg(6)) == [] and len(camera_messages(sim, time_msg(6), resend=True)) == len(out)
    sim.close()


def test_a_process_that_rendered_can_still_train():
    """Mesa's LLVM loaded first made triton's import (torch's first use_deterministic_algorithms)
    segfault; render.py loads triton before the first GL context. In a fresh process, as a node runs."""
    import subprocess
    import sys

    code = ("from oil_nodes.sim import make_task\n"
            "t = make_task('reacher_camera'); t.reset(0); t.render(t.cameras[0])\n"
            "import torch; torch.use_deterministic_algorithms(True); print('trained after rendering')\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "trained after rendering" in proc.stdout, (proc.returncode, proc.stderr[-2000:])
