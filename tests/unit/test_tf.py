"""Frames' poses from /tf and /tf_static, composed through the tree as of each sample time."""

import numpy as np
import pytest

from oil_nodes import msgtypes
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import IngestError, ingest
from oil_nodes.observe import ObservationAssembler
from oil_nodes.spec import SpecError, TaskSpec
from oil_nodes.tf import TfError, TfTree
from robot_bags import (
    TF_SPEC as SPEC,
    TF_STEPS as STEPS,
    arm_in_base,
    camera_in_base,
    expected_tool_in_camera,
    tool_in_arm,
    transform,
    write_tf_bag,
)

PERIOD_NS, T0 = 20_000_000, 2_000_000_000

@pytest.fixture
def spec_file(tmp_path):
    path = tmp_path / "tf_arm.yaml"
    path.write_text(SPEC)
    return path


def test_a_tool_pose_through_a_static_and_two_moving_transforms(tmp_path, spec_file):
    ingest([write_tf_bag(tmp_path / "run")], spec_file, tmp_path / "tf.oilds")
    ds = Dataset.load(tmp_path / "tf.oilds")
    assert ds.spec.observation_names()[:3] == ["/tf/camera/tool/position.x", "/tf/camera/tool/position.y",
                                               "/tf/camera/tool/position.z"]
    assert len(ds) == STEPS
    for k in range(len(ds)):
        np.testing.assert_allclose(ds.observations[k, :7], expected_tool_in_camera(k), atol=1e-12)
        p, r = arm_in_base(k)
        np.testing.assert_allclose(ds.observations[k, 7:], [p[0], r.as_quat(canonical=True)[2]], atol=1e-12)


def test_a_transform_that_stops_makes_the_samples_stale(tmp_path, spec_file):
    ingest([write_tf_bag(tmp_path / "run", gap_after=10)], spec_file, tmp_path / "tf.oilds")
    report = Dataset.load(tmp_path / "tf.oilds").report
    # The tool's transform stops after step 10: from step 13 on it is older than 50 ms.
    assert report["counts"]["stale_dropped"] == STEPS - 13


def test_live_frames_as_the_policy_server_builds_them(tmp_path):
    spec = TaskSpec.from_yaml(SPEC)
    store = msgtypes.typestore()
    tf = store.types["tf2_msgs/msg/TFMessage"]
    assembler = ObservationAssembler(spec, "latest")
    assert assembler.add("/tf_static", tf(transforms=[transform(store, "base_link", "camera", 0, *camera_in_base())]),
                         0) is None
    assert assembler.missing_topics() == ["/tf/camera/tool", "/tf/base_link/arm"]
    t, ns = 8, T0 + 8 * PERIOD_NS
    obs = assembler.add("/tf", tf(transforms=[transform(store, "base_link", "arm", ns, *arm_in_base(t)),
                                              transform(store, "arm", "tool", ns, *tool_in_arm(t))]), ns)
    np.testing.assert_allclose(obs.vector[:7], expected_tool_in_camera(t), atol=1e-12)
    assert assembler.stale_topics(ns + 40_000_000) == [] and assembler.stale_topics(ns + 60_000_000) == ["/tf/camera/tool"]


def test_frames_errors_name_the_frames(tmp_path, spec_file):
    with pytest.raises(TfError, match="no transform from frame 'camera' to 'moon'"):
        tree = TfTree()
        tree.add("base_link", "camera", 0, (0, 0, 0), (0, 0, 0, 1), static=True)
        tree.series("camera", "moon")
    bag = write_tf_bag(tmp_path / "run")
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text(SPEC.replace("child: tool", "child: gripper"))
    with pytest.raises(IngestError, match=r"observation\[0\]: no transform from frame 'camera' to 'gripper'"):
        ingest([bag], wrong, tmp_path / "x.oilds")
    with pytest.raises(SpecError, match=r"observation\[1\].fields\[0\]: 'position.w' is not one of"):
        TaskSpec.from_yaml(SPEC.replace("fields: [position.x, orientation.z]", "fields: [position.w]"))
    with pytest.raises(SpecError, match=r"observation\[0\].tf.child: missing required key"):
        TaskSpec.from_yaml(SPEC.replace("tf: {parent: camera, child: tool}", "tf: {parent: camera}"))
    spec = TaskSpec.from_yaml(SPEC)
    assert spec.input_topics() == {"/tf": "tf2_msgs/msg/TFMessage", "/tf_static": "tf2_msgs/msg/TFMessage"}
