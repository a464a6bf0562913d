"""The task spec: loading, validation errors that name the key, and message <-> vector."""

import copy
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from rosbags.typesys import Stores, get_typestore

from conftest import CONFIG
from oil_nodes.spec import MessageError, SpecError, TaskSpec

EXAMPLE = CONFIG / "example_arm.yaml"
TYPES = get_typestore(Stores.ROS2_JAZZY).types


def example_dict():
    return yaml.safe_load(EXAMPLE.read_text())


def stamp():
    return TYPES["std_msgs/msg/Header"](stamp=TYPES["builtin_interfaces/msg/Time"](sec=3, nanosec=5), frame_id="")


def joint_state(names, position, velocity, effort=()):
    return TYPES["sensor_msgs/msg/JointState"](
        header=stamp(), name=list(names), position=np.array(position, float),
        velocity=np.array(velocity, float), effort=np.array(effort, float),
    )


def point_stamped(x, y, z=0.0):
    return TYPES["geometry_msgs/msg/PointStamped"](header=stamp(), point=TYPES["geometry_msgs/msg/Point"](x=x, y=y, z=z))


def test_example_spec_loads():
    spec = TaskSpec.load(EXAMPLE)
    assert spec.task == "arm_reach"
    assert spec.rate_hz == 50
    assert spec.obs_dim == 6 and spec.action_dim == 2
    assert spec.observation_names() == [
        "/joint_states/position/shoulder", "/joint_states/position/elbow",
        "/joint_states/velocity/shoulder", "/joint_states/velocity/elbow",
        "/target/point.x", "/target/point.y",
    ]
    assert spec.observation[0].max_age_s == 0.05
    assert spec.observation[1].max_age_s is None  # explicit null: never stale
    assert spec.action.low == (-1.0, -1.0)
    assert spec.episodes.source == "episode_events" and spec.episodes.topic == "/episode"


def test_round_trip_through_dict_and_yaml():
    spec = TaskSpec.load(EXAMPLE)
    assert TaskSpec.from_dict(spec.to_dict()) == spec
    assert TaskSpec.from_yaml(spec.to_yaml()) == spec


def test_short_type_names_and_default_max_age():
    d = example_dict()
    d["observation"][0]["type"] = "sensor_msgs/JointState"
    del d["observation"][0]["max_age_s"]
    spec = TaskSpec.from_dict(d)
    assert spec.observation[0].type == "sensor_msgs/msg/JointState"
    assert spec.observation[0].max_age_s == pytest.approx(3 / 50)


def test_joint_state_is_read_by_name_not_order():
    spec = TaskSpec.load(EXAMPLE)
    msg = joint_state(["wrist", "elbow", "shoulder"], [9.0, 2.0, 1.0], [90.0, 20.0, 10.0])
    obs = spec.observation_vector({"/joint_states": msg, "/target": point_stamped(0.5, -0.25)})
    np.testing.assert_array_equal(obs, [1.0, 2.0, 10.0, 20.0, 0.5, -0.25])


@pytest.mark.parametrize(
    "msg, needle",
    [
        (joint_state(["shoulder"], [1.0], [1.0]), "joint(s) ['elbow'] not in the message"),
        (joint_state(["shoulder", "elbow"], [1.0, 2.0], []), "field velocity has 0 values for 2 joint names"),
    ],
)
def test_joint_state_mismatch_names_topic_and_field(msg, needle):
    spec = TaskSpec.load(EXAMPLE)
    with pytest.raises(MessageError) as err:
        spec.observation[0].to_vector(msg)
    assert "/joint_states" in str(err.value) and needle in str(err.value)


def test_missing_topic_is_named():
    spec = TaskSpec.load(EXAMPLE)
    with pytest.raises(MessageError, match="topic /target: no message received yet"):
        spec.observation_vector({"/joint_states": joint_state(["shoulder", "elbow"], [0, 0], [0, 0])})


def test_action_vector_and_message_round_trip():
    spec = TaskSpec.load(EXAMPLE)
    msg = spec.action_message([0.25, -0.5], lambda: SimpleNamespace(data=[]))
    assert msg.data == [0.25, -0.5]
    np.testing.assert_array_equal(spec.action_vector(msg), [0.25, -0.5])
    with pytest.raises(MessageError, match="field data has 3 values, the spec expects 2"):
        spec.action_vector(SimpleNamespace(data=[1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(spec.action.clip(np.array([5.0, -5.0])), [1.0, -1.0])


def test_geometry_pose_twist_and_scalar_sources():
    d = example_dict()
    d["observation"] = [
        {"topic": "/pose", "type": "geometry_msgs/msg/PoseStamped",
         "fields": ["pose.position.x", "pose.orientation.w"]},
        {"topic": "/twist", "type": "geometry_msgs/msg/Twist", "fields": ["linear.x", "angular.z"]},
        {"topic": "/point", "type": "geometry_msgs/msg/Point", "fields": ["z"]},
        {"topic": "/level", "type": "std_msgs/msg/Float64", "fields": ["data"]},
        {"topic": "/array", "type": "std_msgs/msg/Float64MultiArray", "size": 3},
    ]
    spec = TaskSpec.from_dict(d)
    assert spec.obs_dim == 2 + 2 + 1 + 1 + 3
    T = TYPES
    pose = T["geometry_msgs/msg/PoseStamped"](
        header=stamp(),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=1.5, y=0, z=0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=0.75)))
    v3 = T["geometry_msgs/msg/Vector3"]
    twist = T["geometry_msgs/msg/Twist"](linear=v3(x=2.0, y=0, z=0), angular=v3(x=0, y=0, z=-1.0))
    latest = {
        "/pose": pose, "/twist": twist, "/point": T["geometry_msgs/msg/Point"](x=0, y=0, z=4.0),
        "/level": T["std_msgs/msg/Float64"](data=5.0),
        "/array": SimpleNamespace(data=np.array([6.0, 7.0, 8.0])),
    }
    np.testing.assert_array_equal(spec.observation_vector(latest), [1.5, 0.75, 2.0, -1.0, 4.0, 5.0, 6.0, 7.0, 8.0])
    # and back: a Twist command built from a vector
    d["action"] = {"topic": "/cmd_vel", "type": "geometry_msgs/msg/Twist", "fields": ["linear.x", "angular.z"],
                   "low": [-0.5, -1.0], "high": [0.5, 1.0]}
    spec = TaskSpec.from_dict(d)
    cmd = spec.action_message([0.25, -0.75], lambda: SimpleNamespace(
        linear=SimpleNamespace(x=0.0, y=0.0, z=0.0), angular=SimpleNamespace(x=0.0, y=0.0, z=0.0)))
    assert (cmd.linear.x, cmd.angular.z) == (0.25, -0.75)


def test_joint_state_action():
    d = example_dict()
    d["action"] = {"topic": "/joint_commands", "type": "sensor_msgs/msg/JointState", "joints": ["a", "b"],
                   "fields": ["velocity"], "low": [-1, -1], "high": [1, 1]}
    spec = TaskSpec.from_dict(d)
    msg = spec.action_message([0.5, -0.5], lambda: SimpleNamespace(name=[], position=[], velocity=[], effort=[]))
    assert msg.name == ["a", "b"] and msg.velocity == [0.5, -0.5] and msg.position == []


def test_differences_lists_what_changed():
    a = TaskSpec.load(EXAMPLE)
    d = example_dict()
    d["observation"][0]["joints"] = ["elbow", "shoulder"]
    d["action"]["high"] = [2.0, 1.0]
    diffs = a.differences(TaskSpec.from_dict(d))
    assert len(diffs) == 2
    assert diffs[0].startswith("observation:") and diffs[1].startswith("action limits:")
    assert a.differences(TaskSpec.load(EXAMPLE)) == []


def edit(path, value):
    """A copy of the example spec with one key set (value None deletes it)."""
    d = example_dict()
    keys = path.split(".")
    node = d
    for k in keys[:-1]:
        node = node[int(k)] if k.isdigit() else node[k]
    last = int(keys[-1]) if keys[-1].isdigit() else keys[-1]
    if value is None:
        del node[last]
    else:
        node[last] = copy.deepcopy(value)
    return d


BAD_SPECS = [
    ("rate_hz", 0, "rate_hz: must be > 0"),
    ("rate_hz", "fast", "rate_hz: expected a finite number"),
    ("task", None, "task: missing required key"),
    ("extra_key", 1, "extra_key: unknown key"),
    ("version", 7, "version: unsupported spec version 7"),
    ("observation", [], "observation: expected a non-empty list"),
    ("observation.0.type", "sensor_msgs/msg/NoSuchThing", "observation[0].type: unknown message type"),
    ("observation.0.joints", None, "observation[0].joints: JointState needs the joint names"),
    ("observation.0.joints", ["shoulder", "shoulder"], "observation[0].joints: repeated entries ['shoulder']"),
    ("observation.0.fields", ["position", "torque"], "observation[0].fields[1]: 'torque' is not one of"),
    ("observation.0.topic", "joint_states", "observation[0].topic: topic 'joint_states' must be absolute"),
    ("observation.0.max_age_s", -1, "observation[0].max_age_s: must be > 0"),
    ("observation.0.frequency", 3, "observation[0].frequency: unknown key"),
    ("observation.1.fields", ["point.q"],
     "observation[1].fields[0]: 'point.q' is not a numeric field of geometry_msgs/msg/PointStamped"),
    ("observation.1.fields", ["header.stamp.sec"], "observation[1].fields[0]: 'header.stamp.sec' is not a numeric field"),
    ("observation.1.topic", "/joint_states", "observation[1].topic: /joint_states is listed twice"),
    ("action.low", [-1.0], "action.low: expected a list of 2 numbers"),
    ("action.high", [1.0, -2.0], "action.high[1]: must be > action.low[1]"),
    ("action.high", [1.0, float("nan")], "action.high[1]: expected a finite number"),
    ("action.joints", None, "action.size: std_msgs/msg/Float64MultiArray needs 'size' (or 'joints')"),
    ("action.topic", "/target", "action.topic: /target is also an observation topic"),
    ("reward.field", "value", "reward.field: 'value' is not a numeric field of std_msgs/msg/Float64"),
    ("episodes.from", "magic", "episodes.from: 'magic' is not one of episode_events, per_bag, gap"),
    ("episodes.topic", None, "episodes.topic: expected a non-empty string"),
    ("episodes", {"from": "gap"}, "episodes.gap_s: expected a finite number"),
    ("episodes", {"from": "per_bag", "gap_s": 1.0}, "episodes.gap_s: does not apply to episodes from per_bag"),
    ("labels", {"default": "good"}, "labels.default: 'good' is not one of expert, unlabelled"),
    ("on_stale", "ignore", "on_stale: 'ignore' is not one of drop, keep"),
    ("observation.0.omit", {"position": ["wrist"]},
     "observation[0].omit.position: joint(s) ['wrist'] are not in this entry's joints"),
    ("observation.0.omit", {"effort": ["elbow"]}, "observation[0].omit.effort: unknown key"),
    ("observation.0.omit", {"position": ["shoulder", "elbow"], "velocity": ["shoulder", "elbow"]},
     "observation[0].omit: leaves nothing of the topic"),
    ("observation.1.omit", {"point.x": ["a"]}, "observation[1].omit: omit applies to joints picked by name"),
    ("observation.0.clip", {"velocity": [1.0, -1.0]}, "observation[0].clip.velocity: low must be < high"),
    ("observation.0.clip", {"velocity": 10}, "observation[0].clip.velocity: expected [low, high]"),
    ("observation.1.clip", {"point.z": [0, 1]}, "observation[1].clip.point.z: unknown key"),
    ("observation_order", ["/target", "/joint_states/pos"],
     "observation_order: no prefix matches ['/joint_states/velocity/shoulder'"),
    ("observation_order", ["/target", "/nothing"], "observation_order[1]: '/nothing' starts none of"),
    ("action.max_step", 0.1, "action.max_step: applies to relative actions only (set relative_to)"),
    ("action.relative_to", "/joint_states/effort",
     "action.relative_to: '/joint_states/effort/shoulder' is not in the observation vector (its names: "),
    ("action.relative_to", ["/joint_states/position/shoulder"],
     "action.relative_to: names 1 observation entries for 2 action dimensions"),
    ("action.relative_to", ["/joint_states/position/shoulder", "/target/point.z"],
     "action.relative_to[1]: '/target/point.z' is not in the observation vector"),
    ("observation_order", ["/target", "/joint_states", "/joint_states/velocity"],
     "observation_order[2]: /joint_states/velocity/shoulder is also matched by '/joint_states'"),
]


@pytest.mark.parametrize("path, value, message", BAD_SPECS, ids=[b[0] + "=" + repr(b[1]) for b in BAD_SPECS])
def test_bad_spec_names_the_key(path, value, message):
    with pytest.raises(SpecError) as err:
        TaskSpec.from_dict(edit(path, value), source="bad.yaml")
    assert str(err.value).startswith("task spec bad.yaml: ")
    assert message in str(err.value)


def test_relative_actions_name_their_observation_entries():
    d = example_dict()
    d["action"]["relative_to"] = "/joint_states/position"  # each joint's target from its measured position
    with pytest.raises(SpecError, match="action.max_step: needed with relative_to"):
        TaskSpec.from_dict(d)
    d["action"]["max_step"] = [0.1, 0.2]
    with pytest.raises(SpecError, match=r"action.max_step\[0\]: must be > 0"):
        TaskSpec.from_dict({**d, "action": {**d["action"], "max_step": [0.0, 0.2]}})
    d["observation_order"] = ["/target", "/joint_states/velocity", "/joint_states/position"]
    spec = TaskSpec.from_dict(d)
    assert spec.action.relative_to == ("/joint_states/position/shoulder", "/joint_states/position/elbow")
    assert spec.relative_index() == [4, 5]  # after the target and the velocities
    assert spec.action.max_step == (0.1, 0.2)
    assert TaskSpec.from_dict(spec.to_dict()).relative_index() == [4, 5]  # stored with the spec
    d["action"]["relative_to"] = ["/target/point.y", "/joint_states/velocity/elbow"]
    assert TaskSpec.from_dict(d).relative_index() == [1, 3]
    assert TaskSpec.from_dict(example_dict()).relative_index() is None


def test_omit_clip_and_observation_order_shape_the_vector():
    """A JointState entry can leave joints out of one field and clip another;
    observation_order then moves whole groups of names (gymnasium's layouts)."""
    d = example_dict()
    d["observation"][0]["omit"] = {"position": ["shoulder"]}
    d["observation"][0]["clip"] = {"velocity": [-10.0, 10.0]}
    d["observation_order"] = ["/joint_states/position", "/target", "/joint_states/velocity"]
    spec = TaskSpec.from_dict(d)
    assert spec.obs_dim == 5
    assert spec.observation_names() == [
        "/joint_states/position/elbow", "/target/point.x", "/target/point.y",
        "/joint_states/velocity/shoulder", "/joint_states/velocity/elbow"]
    latest = {"/joint_states": joint_state(["elbow", "shoulder"], [0.2, 0.1], [-30.0, 3.0]),
              "/target": point_stamped(0.5, 0.6)}
    np.testing.assert_array_equal(spec.observation_vector(latest), [0.2, 0.5, 0.6, 3.0, -10.0])
    latest["/joint_states"] = joint_state(["elbow", "shoulder"], [0.2, 0.1], [float("nan"), 3.0])
    assert np.isnan(spec.observation_vector(latest)[-1])  # clipping keeps NaN for on_nonfinite
    plain = TaskSpec.from_dict(example_dict())
    assert any("clip" in line for line in spec.differences(plain))
    with pytest.raises(MessageError, match="omits values"):
        spec.observation[0].to_message([0.2, 3.0, -10.0], SimpleNamespace())


def test_unreadable_and_invalid_yaml_files(tmp_path):
    with pytest.raises(SpecError, match="cannot read"):
        TaskSpec.load(tmp_path / "missing.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("task: [unclosed\n")
    with pytest.raises(SpecError, match=f"task spec {broken}: not valid YAML"):
        TaskSpec.load(broken)
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    with pytest.raises(SpecError, match="expected a mapping"):
        TaskSpec.load(scalar)
