"""The live assembler with a camera (reacher_camera's spec): frames decoded on arrival by
camera.preprocess, held as-of beside the vector, missing and stale per camera."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from oil_nodes.camera import compressed_fields, image_fields, preprocess
from oil_nodes.observe import ObservationAssembler
from oil_nodes.sim.tasks import config_path
from oil_nodes.spec import MessageError, TaskSpec

SPEC = TaskSpec.load(config_path("reacher_camera"))
CAM = SPEC.camera("top")
TOPIC = CAM.topic
MS = 1_000_000


def stamp(ns):
    return SimpleNamespace(sec=ns // 10**9, nanosec=ns % 10**9)


def joints(ns, q=0.5):
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp(ns)), name=["joint0", "joint1"],
                           position=[q, -q], velocity=[0.1, 0.2], effort=[])


def picture(seed: int) -> np.ndarray:
    """A 168x168 RGB picture (twice the spec's size: preprocess shrinks it)."""
    y, x = np.mgrid[0:168, 0:168]
    return np.stack([(x + seed) % 256, (y * 3 + seed) % 256, (x ^ y) % 256], -1).astype(np.uint8)


def jpeg(ns, seed=0):
    return SimpleNamespace(header=SimpleNamespace(stamp=stamp(ns)), **compressed_fields(picture(seed)))


def test_no_observation_until_a_frame_then_each_carries_the_latest_frame():
    a = ObservationAssembler(SPEC)
    assert a.add("/joint_states", joints(10 * MS), 10 * MS) is None  # no frame yet
    assert a.missing_topics() == [TOPIC]
    with pytest.raises(MessageError, match=TOPIC):
        a.current()
    assert a.add(TOPIC, jpeg(20 * MS, seed=1), 21 * MS) is None  # a frame never completes a step
    obs = a.add("/joint_states", joints(20 * MS), 22 * MS)
    assert obs.stamp_ns == 20 * MS and obs.vector.tolist() == [0.5, -0.5, 0.1, 0.2]
    expected = preprocess(CAM, jpeg(20 * MS, seed=1))  # what ingest stores for the same message
    assert obs.frames.keys() == {"top"} and np.array_equal(obs.frames["top"], expected)
    assert obs.frames["top"].shape == (84, 84, 3) and obs.frames["top"].dtype == np.uint8
    # The next step has no new frame (25 Hz camera, 50 Hz control): it holds the last one.
    held = a.add("/joint_states", joints(40 * MS), 41 * MS)
    assert np.array_equal(held.frames["top"], expected)
    a.add(TOPIC, jpeg(60 * MS, seed=2), 61 * MS)
    newer = a.add("/joint_states", joints(60 * MS), 62 * MS)
    assert not np.array_equal(newer.frames["top"], expected)
    assert np.array_equal(held.frames["top"], expected)  # an emitted observation keeps its frame
    status = a.camera_status["top"]
    assert status.stamp_ns == 60 * MS and status.receive_ns == 61 * MS and status.decode_ms > 0


def test_a_frame_is_an_observation_in_latest_mode_and_a_raw_image_works_too():
    spec = replace(SPEC, cameras=(replace(CAM, topic="/camera/top/image_raw", type="sensor_msgs/msg/Image"),))
    a = ObservationAssembler(spec, "latest")
    assert a.add("/camera/top/image_raw", SimpleNamespace(header=SimpleNamespace(stamp=stamp(5 * MS)),
                                                          **image_fields(picture(3), "bgr8")), 0) is None
    obs = a.add("/joint_states", joints(6 * MS), 0)
    assert obs is not None and obs.frames["top"].shape == (84, 84, 3)
    again = a.add("/camera/top/image_raw", SimpleNamespace(header=SimpleNamespace(stamp=stamp(7 * MS)),
                                                           **image_fields(picture(4), "rgb8")), 0)
    assert again is not None and again.stamp_ns == 6 * MS  # the vector's stamp; a new frame
    assert not np.array_equal(again.frames["top"], obs.frames["top"])


def test_a_stale_frame_is_a_stale_topic_and_a_bad_one_names_its_field():
    a = ObservationAssembler(SPEC)
    a.add(TOPIC, jpeg(0), 0)
    a.add("/joint_states", joints(100 * MS), 100 * MS)
    assert a.stale_topics(100 * MS) == []  # max_age_s 0.1
    assert a.stale_topics(101 * MS) == [TOPIC]
    bad = SimpleNamespace(header=SimpleNamespace(stamp=stamp(0)), format="jpeg", data=b"not a jpeg")
    with pytest.raises(MessageError, match=f"topic {TOPIC}: field data"):
        a.add(TOPIC, bad, 0)
    a.reset()
    assert a.missing_topics() == ["/joint_states", TOPIC] and a.camera_status == {}
