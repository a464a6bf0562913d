"""Custom message types (defined in the bag, or in .msg files the spec names) and arrays:
a vendor arm's state read like a JointState, whole fixed arrays, array elements."""

import json
import textwrap

import numpy as np
import pytest

from oil_nodes import msgtypes
from oil_nodes.bagio import BagWriter
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import IngestError, ingest
from oil_nodes.nodes import spec_check
from oil_nodes.spec import SpecError, TaskSpec
from robot_bags import ARM_TRAJECTORY_SPEC, PERIOD_NS, STEPS, T0, write_trajectory_bag

ARM_STATE = "std_msgs/Header header\nstring[] joint_names\nfloat64[] q\nfloat64[] dq\nuint8 mode\n"
FORCE_TORQUE = "std_msgs/Header header\nfloat64[6] wrench\nacme_msgs/Tool tool\n"
TOOL = "float64[3] position\nfloat32 grip\n"
DEFINITIONS = {"acme_msgs/msg/ArmState": ARM_STATE, "acme_msgs/msg/ForceTorque": FORCE_TORQUE,
               "acme_msgs/msg/Tool": TOOL}
ORDER_IN_BAG = ["wrist", "shoulder", "elbow"]  # not the spec's order
SPEC = """
version: 1
task: vendor_arm
rate_hz: 50
observation:
  - topic: /arm/state
    type: acme_msgs/msg/ArmState
    names: joint_names
    joints: [shoulder, elbow, wrist]
    fields: [q, dq]
  - topic: /arm/ft
    type: acme_msgs/msg/ForceTorque
    fields: [wrench]            # a whole float64[6]
action:
  topic: /arm/command
  type: std_msgs/msg/Float64MultiArray
  joints: [shoulder, elbow, wrist]
  low: [-1, -1, -1]
  high: [1, 1, 1]
episodes: {from: per_bag}
"""


def q(t, joint):  # the joint's position at step t, known to the test
    return 10.0 * ["shoulder", "elbow", "wrist"].index(joint) + 0.01 * t


def write_vendor_bag(path, storage="mcap", tool_positions=3):
    defs = dict(DEFINITIONS)
    if tool_positions != 3:  # another robot's firmware: a different Tool
        defs["acme_msgs/msg/Tool"] = f"float64[{tool_positions}] position\nfloat32 grip\n"
    store = msgtypes.store_with(defs)
    T, H, Time = (store.types[n] for n in ("acme_msgs/msg/Tool", "std_msgs/msg/Header", "builtin_interfaces/msg/Time"))
    bag = BagWriter(path, storage, store)
    for topic, msgtype in (("/arm/state", "acme_msgs/msg/ArmState"), ("/arm/ft", "acme_msgs/msg/ForceTorque"),
                           ("/arm/command", "std_msgs/msg/Float64MultiArray")):
        bag.add_topic(topic, msgtype)
    bag.open()
    for t in range(STEPS):
        ns = T0 + t * PERIOD_NS
        header = H(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="base")
        state = store.types["acme_msgs/msg/ArmState"](
            header=header, joint_names=ORDER_IN_BAG, q=np.array([q(t, j) for j in ORDER_IN_BAG]),
            dq=np.array([-q(t, j) for j in ORDER_IN_BAG]), mode=2)
        ft = store.types["acme_msgs/msg/ForceTorque"](
            header=header, wrench=np.arange(6.0) + t,
            tool=T(position=np.arange(float(tool_positions)) * 100 + t, grip=0.5))
        bag.write("/arm/state", ns, store.serialize_cdr(state, "acme_msgs/msg/ArmState"))
        bag.write("/arm/ft", ns, store.serialize_cdr(ft, "acme_msgs/msg/ForceTorque"))
        cmd = store.types["std_msgs/msg/Float64MultiArray"](
            layout=store.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0), data=np.full(3, 0.1 * (t % 5)))
        bag.write("/arm/command", ns, store.serialize_cdr(cmd, "std_msgs/msg/Float64MultiArray"))
    bag.close()
    return path


@pytest.fixture
def spec_file(tmp_path):
    path = tmp_path / "vendor_arm.yaml"
    path.write_text(SPEC)
    return path


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_vendor_state_defined_only_in_the_bag_is_read_like_a_joint_state(tmp_path, spec_file, storage):
    bag = write_vendor_bag(tmp_path / "arm_run", storage)
    ingest([bag], spec_file, tmp_path / "arm.oilds")
    ds = Dataset.load(tmp_path / "arm.oilds")  # its spec carries the definitions: no bag needed to read it
    assert ds.spec.observation_names()[:6] == [f"/arm/state/{f}/{j}" for f in ("q", "dq")
                                               for j in ("shoulder", "elbow", "wrist")]
    assert ds.spec.observation_names()[6:] == [f"/arm/ft/wrench/{i}" for i in range(6)]
    obs = ds.observations
    t = np.arange(len(obs))
    for k, joint in enumerate(("shoulder", "elbow", "wrist")):
        np.testing.assert_array_equal(obs[:, k], [q(i, joint) for i in t])  # reordered by name
        np.testing.assert_array_equal(obs[:, 3 + k], [-q(i, joint) for i in t])
    np.testing.assert_array_equal(obs[:, 6:12], np.arange(6.0) + t[:, None])
    assert set(ds.spec.custom_types()) == {"acme_msgs/msg/ArmState", "acme_msgs/msg/ForceTorque"}


def test_array_elements_and_scalars_of_a_custom_type(tmp_path):
    bag = write_vendor_bag(tmp_path / "arm_run")
    spec = tmp_path / "elements.yaml"
    spec.write_text(SPEC.replace("fields: [wrench]", "fields: ['wrench[5]', 'tool.position[2]', tool.grip]"))
    ingest([bag], spec, tmp_path / "arm.oilds")
    ds = Dataset.load(tmp_path / "arm.oilds")
    assert ds.spec.observation_names()[6:] == ["/arm/ft/wrench[5]", "/arm/ft/tool.position[2]", "/arm/ft/tool.grip"]
    t = np.arange(len(ds))
    np.testing.assert_array_equal(ds.observations[:, 6:], np.stack([5.0 + t, 200.0 + t, np.full(len(t), 0.5)], 1))


def test_whole_fixed_arrays_take_their_size_from_the_type(tmp_path):
    spec = TaskSpec.from_yaml(SPEC, bag_definitions=DEFINITIONS)
    assert spec.observation[1].dim == 6 and spec.observation[1].is_array
    two = TaskSpec.from_yaml(SPEC.replace("fields: [wrench]", "fields: [q, dq]\n    size: 3").replace(
        "acme_msgs/msg/ForceTorque", "acme_msgs/msg/ArmState"), bag_definitions=DEFINITIONS)
    assert two.observation[1].names() == [f"/arm/ft/{f}/{i}" for f in ("q", "dq") for i in range(3)]


def test_the_spec_alone_names_what_is_missing_and_takes_msg_files(tmp_path, spec_file):
    with pytest.raises(SpecError, match=r"observation\[0\].type: unknown message type 'acme_msgs/msg/ArmState'.*types"):
        TaskSpec.load(spec_file)
    msg = tmp_path / "msg"
    msg.mkdir()
    for name, text in DEFINITIONS.items():
        (msg / f"{name.rsplit('/', 1)[1]}.msg").write_text(text)
    typed = tmp_path / "typed.yaml"
    typed.write_text(SPEC + "types:\n  acme_msgs/msg/ArmState: msg/ArmState.msg\n"
                     "  acme_msgs/msg/ForceTorque: msg/ForceTorque.msg\n  acme_msgs/msg/Tool: msg/Tool.msg\n")
    spec = TaskSpec.load(typed)
    assert spec.obs_dim == 6 + 6
    # Stored specs carry the text, not the paths.
    again = TaskSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert again.custom_types()["acme_msgs/msg/ArmState"] == ARM_STATE
    # Old bags without definitions ingest through the spec's own.
    bag = write_vendor_bag(tmp_path / "arm_run")
    ingest([bag], typed, tmp_path / "arm.oilds")


def test_a_bag_whose_definition_differs_from_the_specs_is_refused(tmp_path):
    msg = tmp_path / "Tool.msg"
    msg.write_text(TOOL)
    typed = tmp_path / "typed.yaml"
    typed.write_text(SPEC + f"types:\n  acme_msgs/msg/Tool: {msg}\n")
    with pytest.raises(SpecError, match=r"types.acme_msgs/msg/Tool: the bag's definition of it has other fields"):
        ingest([write_vendor_bag(tmp_path / "other_arm", tool_positions=4)], typed, tmp_path / "x.oilds")


BAD = [
    ("names: joint_names", "names: q", r"observation\[0\].names: 'q' is not a string array of acme_msgs/msg/ArmState"),
    ("fields: [q, dq]", "fields: [q, mode]", r"observation\[0\].fields\[1\]: 'mode' is not a numeric sequence"),
    ("fields: [wrench]", "fields: ['tool.position[3]']",
     r"observation\[1\].fields\[0\]: 'tool.position\[3\]': tool.position has 3 elements"),
    ("fields: [wrench]", "fields: [wrench, tool.grip]",
     r"observation\[1\].fields\[0\]: 'wrench' is not a numeric field .*\(or list whole arrays only\)"),
    ("fields: [wrench]", "fields: [wrench, tool.position]", r"observation\[1\].fields: arrays of different lengths \[6, 3\]"),
    ("fields: [wrench]", "fields: [wrench]\n    size: 4", r"observation\[1\].size: 4, but wrench has 6 elements"),
    ("fields: [wrench]", "fields: ['wrench[x]']", r"an element is written name\[index\]"),
]


@pytest.mark.parametrize("old, new, message", BAD, ids=[b[1] for b in BAD])
def test_bad_array_and_name_keys_are_named(old, new, message):
    assert old in SPEC
    with pytest.raises(SpecError, match=message):
        TaskSpec.from_yaml(SPEC.replace(old, new), bag_definitions=DEFINITIONS)


def test_spec_check_against_a_bag(tmp_path, spec_file, capsys):
    bag = write_vendor_bag(tmp_path / "arm_run")
    assert spec_check.main([str(spec_file), "--bag", str(bag)]) == 0
    assert "every topic of the spec is there" in capsys.readouterr().out
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text(SPEC.replace("/arm/command", "/arm/cmd"))
    assert spec_check.main([str(wrong), "--bag", str(bag)]) == 1
    assert "action: topic /arm/cmd is not in the bag" in capsys.readouterr().err
    assert spec_check.main([str(spec_file)]) == 1  # without the bag, the types are unknown
    assert "unknown message type" in capsys.readouterr().err


# rosbag2's cdr_test bag holds test_msgs/msg/BasicTypes on /test_topic and test_msgs/msg/Arrays
# on /array_topic; this bag has the same shape (BasicTypes as test_msgs defines it; Arrays' numeric
# and string arrays), written here.
BASIC_TYPES = textwrap.dedent("""\
    bool bool_value
    byte byte_value
    char char_value
    float32 float32_value
    float64 float64_value
    int8 int8_value
    uint8 uint8_value
    int16 int16_value
    uint16 uint16_value
    int32 int32_value
    uint32 uint32_value
    int64 int64_value
    uint64 uint64_value
    """)
ARRAYS = textwrap.dedent("""\
    bool[3] bool_values
    float32[3] float32_values
    float64[3] float64_values
    int32[3] int32_values
    string[3] string_values
    test_msgs/BasicTypes[3] basic_types_values
    """)
CDR_TEST_SPEC = """
version: 1
task: cdr_test
rate_hz: 10
observation:
  - topic: /test_topic
    type: test_msgs/msg/BasicTypes
    fields: [float64_value, int32_value, uint8_value, bool_value]
    max_age_s: null
action:
  topic: /array_topic
  type: test_msgs/msg/Arrays
  fields: [float64_values]
  low: [-10, -10, -10]
  high: [10, 10, 10]
episodes: {from: per_bag}
"""


def test_a_bag_of_rosbag2s_cdr_test_shape(tmp_path):
    store = msgtypes.store_with({"test_msgs/msg/BasicTypes": BASIC_TYPES, "test_msgs/msg/Arrays": ARRAYS})
    B, A = store.types["test_msgs/msg/BasicTypes"], store.types["test_msgs/msg/Arrays"]
    basic = lambda i: B(True, 1, 2, 1.5, 2.5 + i, -3, 4, -5, 6, 7 + i, 8, -9, 10)  # noqa: E731
    bag = BagWriter(tmp_path / "cdr_test", "sqlite3", store)
    bag.add_topic("/test_topic", "test_msgs/msg/BasicTypes")
    bag.add_topic("/array_topic", "test_msgs/msg/Arrays")
    bag.open()
    for i in range(10):
        ns = T0 + i * 100_000_000
        bag.write("/test_topic", ns, store.serialize_cdr(basic(i), "test_msgs/msg/BasicTypes"))
        arrays = A(np.array([True, False, True]), np.array([1, 2, 3], np.float32), np.array([i, -i, 0.5]),
                   np.array([1, 2, 3], np.int32), ["a", "b", "c"], [basic(0), basic(1), basic(2)])
        bag.write("/array_topic", ns, store.serialize_cdr(arrays, "test_msgs/msg/Arrays"))
    bag.close()
    spec = tmp_path / "cdr_test.yaml"
    spec.write_text(CDR_TEST_SPEC)
    ingest([tmp_path / "cdr_test"], spec, tmp_path / "cdr.oilds")
    ds = Dataset.load(tmp_path / "cdr.oilds")
    i = np.arange(len(ds))
    np.testing.assert_array_equal(ds.observations, np.stack([2.5 + i, 7 + i, np.full(len(i), 4), np.ones(len(i))], 1))
    np.testing.assert_array_equal(ds.actions, np.stack([i, -i, np.full(len(i), 0.5)], 1))


def test_an_unknown_type_in_a_bag_without_definitions_is_named(tmp_path):
    bag = write_vendor_bag(tmp_path / "arm_run")
    spec = tmp_path / "s.yaml"
    spec.write_text(SPEC.replace("acme_msgs/msg/ArmState", "vendor_msgs/msg/Missing"))
    with pytest.raises(SpecError, match="unknown message type 'vendor_msgs/msg/Missing'"):
        ingest([bag], spec, tmp_path / "x.oilds")
    with pytest.raises(IngestError, match="no bags given"):
        ingest([], spec, tmp_path / "x.oilds")


def test_a_recorder_embeds_the_specs_custom_types_and_installed_ones(tmp_path):
    from oil_nodes.nodes.record import installed_definition, recording_typestore

    spec = TaskSpec.from_yaml(SPEC, bag_definitions=DEFINITIONS)
    store = recording_typestore(["acme_msgs/msg/ArmState", "acme_msgs/msg/ForceTorque"], spec)
    assert {"acme_msgs/msg/ArmState", "acme_msgs/msg/ForceTorque", "acme_msgs/msg/Tool"} <= set(store.fielddefs)
    bag = BagWriter(tmp_path / "rec", "mcap", store)
    assert bag.add_topic("/arm/state", "acme_msgs/msg/ArmState")  # stamped: it has a header
    with pytest.raises(KeyError, match="no installed package vendor_msgs has it"):
        bag.add_topic("/x", "vendor_msgs/msg/Missing")
    bag.abort()
    assert "uint8 START" in installed_definition("oil_msgs/msg/EpisodeEvent")
    assert installed_definition("vendor_msgs/msg/Missing") is None


@pytest.mark.parametrize("points", ["one", "two", "mixed"])
def test_a_joint_trajectory_commanded_arm(tmp_path, points):
    spec_path = tmp_path / "traj.yaml"
    spec_path.write_text(ARM_TRAJECTORY_SPEC)
    ingest([write_trajectory_bag(tmp_path / "arm", points)], spec_path, tmp_path / "arm.oilds")
    ds = Dataset.load(tmp_path / "arm.oilds")
    t = np.arange(len(ds))
    # The first point's positions, by name (the controller's order is elbow, shoulder); stamp 0 -> log time.
    np.testing.assert_array_equal(ds.actions, np.stack([-0.01 * t, 0.02 * t], 1))
    np.testing.assert_array_equal(ds.observations[:, :2], np.stack([-t, t], 1).astype(float))
    assert len(ds) == STEPS


def test_commands_written_as_trajectories_and_twists():
    from geometry_msgs.msg import Twist
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    spec = TaskSpec.from_yaml(ARM_TRAJECTORY_SPEC)
    msg = spec.action_message([0.5, -1.5], JointTrajectory, JointTrajectoryPoint)
    assert list(msg.joint_names) == ["shoulder", "elbow"] and len(msg.points) == 1
    assert list(msg.points[0].positions) == [0.5, -1.5]
    assert (msg.points[0].time_from_start.sec, msg.points[0].time_from_start.nanosec) == (0, 20_000_000)
    np.testing.assert_array_equal(spec.action_vector(msg), [0.5, -1.5])
    twist = TaskSpec.from_yaml(ARM_TRAJECTORY_SPEC.replace(
        """  type: trajectory_msgs/msg/JointTrajectory
  joints: [shoulder, elbow]""", """  type: geometry_msgs/msg/Twist
  fields: [linear.x, angular.z]""").replace("/arm_controller/joint_trajectory", "/cmd_vel"))
    cmd = twist.action_message([0.3, -0.2], Twist)
    assert (cmd.linear.x, cmd.linear.y, cmd.angular.z) == (0.3, 0.0, -0.2)
    with pytest.raises(SpecError, match=r"action.fields\[0\]: 'position' is not one of positions"):
        TaskSpec.from_yaml(ARM_TRAJECTORY_SPEC.replace("  joints: [shoulder, elbow]\n  low",
                                                       "  joints: [shoulder, elbow]\n  fields: [position]\n  low"))
