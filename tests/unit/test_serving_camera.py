"""CommandGuard with a camera policy: it acts on the vector and the frame together, and an
observation without the frame, or with a frame of another shape, is refused by name."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import CONFIG, REPO
from oil_nodes.checkpoint import Checkpoint
from oil_nodes.ingest import ingest
from oil_nodes.observe import Observation
from oil_nodes.serving import INVALID, OK, SAFE, CommandGuard
from oil_nodes.train import train


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    work = tmp_path_factory.mktemp("camera_policy")
    ingest([REPO / "bags" / "reacher_camera_mixed_mcap"], CONFIG / "reacher_camera.yaml", work / "ds.oilds")
    path = train(work / "ds.oilds", "bc", work / "policy.safetensors", {"steps": 2, "batch_size": 8})["checkpoint"]
    return Checkpoint.load(path)


def test_acts_on_vector_and_frame_and_refuses_a_missing_or_misshapen_frame(checkpoint):
    guard = CommandGuard(checkpoint.spec, checkpoint, safe_command="zero")
    vector = np.array([0.3, -0.2, 0.0, 0.1])
    frame = np.random.default_rng(0).integers(0, 256, (84, 84, 3), dtype=np.uint8)
    ok = guard.decide(Observation(vector, 10, {"top": frame}), 10)
    assert ok.status == OK and np.array_equal(ok.command, checkpoint.act(vector, {"top": frame}))
    other = guard.decide(Observation(vector, 20, {"top": np.zeros_like(frame)}), 20)
    assert not np.array_equal(other.command, ok.command)  # the policy looks at the picture
    missing = guard.decide(Observation(vector, 30, {}), 30)
    assert missing.status == SAFE and "no frame from camera top (/camera/top/image_raw/compressed)" in missing.reason
    small = guard.decide(Observation(vector, 40, {"top": frame[:42]}), 40)
    assert small.status == SAFE and "camera top: frame (42, 84, 3) uint8, the policy takes (84, 84, 3) uint8" in small.reason
    assert guard.counters.invalid_observations == 2 and INVALID == "invalid_observations"
