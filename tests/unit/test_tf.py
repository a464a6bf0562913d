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


def test_a_synchronized_step_waits_for_its_own_frame_whichever_comes_first():
    """A simulator stamps /tf with the step's time: the step's observation holds that step's
    pose, whether /tf arrives before or after the joint states (DDS keeps no order across
    topics), as ingest takes the pose stamped at the sample time."""
    spec = TaskSpec.from_yaml(SPEC.replace("""  - tf: {parent: camera, child: tool}
    max_age_s: 0.05
""", """  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [j]
    fields: [position]
"""))
    store = msgtypes.typestore()
    T = store.types

    def joints(ns, q):
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        return T["sensor_msgs/msg/JointState"](header=T["std_msgs/msg/Header"](stamp=stamp, frame_id=""),
                                               name=["j"], position=np.array([q]), velocity=np.empty(0),
                                               effort=np.empty(0))

    def frame(ns, t):
        return T["tf2_msgs/msg/TFMessage"](transforms=[transform(store, "base_link", "arm", ns, *arm_in_base(t))])

    assembler = ObservationAssembler(spec, "synchronized")
    for t, tf_first in ((0, True), (1, False), (2, True), (3, False), (4, False)):
        ns = T0 + t * PERIOD_NS
        if tf_first:
            assert assembler.add("/tf", frame(ns, t), ns) is None
            obs = assembler.add("/joint_states", joints(ns, t), ns)
        else:
            assert assembler.add("/joint_states", joints(ns, t), ns) is None, t  # waits for its frame
            obs = assembler.add("/tf", frame(ns, t), ns)
        assert obs is not None and obs.stamp_ns == ns, t
        np.testing.assert_allclose(obs.vector, [t, 0.01 * t, arm_in_base(t)[1].as_quat(canonical=True)[2]])
    # Live, the tree keeps each edge's newest transform only (it would grow with every step), and
    # a transform that comes late, older than the one held, does not replace it.
    assert [len(e.times) for e in assembler.tree.edges.values()] == [1]
    assembler.add("/tf", frame(T0, 0), T0 + 9 * PERIOD_NS)
    assert assembler.current().vector[1] == pytest.approx(0.04)
    # A frame stamped on a clock of its own never holds a step: the latest pose is taken.
    other = ObservationAssembler(spec, "synchronized")
    other.add("/tf", frame(T0 - 7, 1), T0)
    for t in range(3):
        obs = other.add("/joint_states", joints(T0 + t * PERIOD_NS, t), T0 + t * PERIOD_NS)
        assert obs is not None and obs.vector[1] == pytest.approx(0.01)
