"""Bags shaped like a real robot's logs, written for the tests (shared by unit and integration tests)."""

import numpy as np
from scipy.spatial.transform import Rotation

from oil_nodes import msgtypes
from oil_nodes.bagio import BagWriter

STEPS, PERIOD_NS, T0 = 25, 20_000_000, 1_000_000_000

ARM_TRAJECTORY_SPEC = """
version: 1
task: trajectory_arm
rate_hz: 50
observation:
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [shoulder, elbow]
    fields: [position, velocity]
action:
  topic: /arm_controller/joint_trajectory
  type: trajectory_msgs/msg/JointTrajectory
  joints: [shoulder, elbow]
  low: [-2, -2]
  high: [2, 2]
episodes: {from: per_bag}
"""


def write_trajectory_bag(path, points="one"):
    """An arm commanded as ros2_control's joint_trajectory_controller is: one point a period
    ahead, joints in the controller's order, stamp 0 ("start now"); the state at 50 Hz."""
    store = msgtypes.typestore()
    H, Time, Dur = (store.types[n] for n in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time",
                                             "builtin_interfaces/msg/Duration"))
    JS, JT, JTP = (store.types[n] for n in ("sensor_msgs/msg/JointState", "trajectory_msgs/msg/JointTrajectory",
                                            "trajectory_msgs/msg/JointTrajectoryPoint"))
    bag = BagWriter(path, "mcap", store)
    bag.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    bag.add_topic("/arm_controller/joint_trajectory", "trajectory_msgs/msg/JointTrajectory")
    bag.open()
    empty = np.zeros(0)
    for t in range(STEPS):
        ns = T0 + t * PERIOD_NS
        stamp = Time(sec=ns // 10**9, nanosec=ns % 10**9)
        bag.write("/joint_states", ns, store.serialize_cdr(JS(
            header=H(stamp=stamp, frame_id=""), name=["elbow", "shoulder"], position=np.array([t, -t], float),
            velocity=np.array([0.5, -0.5]), effort=empty), "sensor_msgs/msg/JointState"))
        point = JTP(positions=np.array([0.02 * t, -0.01 * t]), velocities=empty, accelerations=empty, effort=empty,
                    time_from_start=Dur(sec=0, nanosec=PERIOD_NS))
        later = JTP(positions=np.array([9.0, 9.0]), velocities=empty, accelerations=empty, effort=empty,
                    time_from_start=Dur(sec=0, nanosec=2 * PERIOD_NS))
        bag.write("/arm_controller/joint_trajectory", ns + 1000, store.serialize_cdr(JT(
            header=H(stamp=Time(sec=0, nanosec=0), frame_id=""), joint_names=["elbow", "shoulder"],
            points={"one": [point], "two": [point, later], "mixed": [point, later] if t % 2 else [point]}[points]),
            "trajectory_msgs/msg/JointTrajectory"))
    bag.close()
    return path




# A TF tree: base_link -> camera (static), base_link -> arm (moving), arm -> tool (moving, every other step).
TF_STEPS, TF_T0 = 30, 2_000_000_000
TF_SPEC = """
version: 1
task: tf_arm
rate_hz: 50
observation:
  - tf: {parent: camera, child: tool}
    max_age_s: 0.05
  - tf: {parent: base_link, child: arm}
    fields: [position.x, orientation.z]
action:
  topic: /cmd
  type: std_msgs/msg/Float64MultiArray
  size: 1
  low: [-1]
  high: [1]
episodes: {from: per_bag}
"""


def camera_in_base():
    return np.array([0.0, 0.2, 1.0]), Rotation.from_euler("z", 90, degrees=True)


def arm_in_base(t):
    return np.array([0.01 * t, 0.0, 0.0]), Rotation.from_euler("z", 0.1 * t)


def tool_in_arm(t):  # published every other step: as of an odd step, the even step before
    t -= t % 2
    return np.array([0.5, 0.0, 0.02 * t]), Rotation.from_euler("x", 0.05 * t)


def matrix(p, r):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r.as_matrix(), p
    return m


def expected_tool_in_camera(t):
    m = np.linalg.inv(matrix(*camera_in_base())) @ matrix(*arm_in_base(t)) @ matrix(*tool_in_arm(t))
    q = Rotation.from_matrix(m[:3, :3]).as_quat(canonical=True)
    return np.concatenate([m[:3, 3], q])


def transform(store, parent, child, ns, p, r):
    T = store.types
    stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    q = r.as_quat()
    return T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](stamp=stamp, frame_id=parent), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
            rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))


def write_tf_bag(path, gap_after=None):
    store = msgtypes.typestore()
    tf = store.types["tf2_msgs/msg/TFMessage"]
    bag = BagWriter(path, "mcap", store)
    for topic, msgtype in (("/tf", "tf2_msgs/msg/TFMessage"), ("/tf_static", "tf2_msgs/msg/TFMessage"),
                           ("/cmd", "std_msgs/msg/Float64MultiArray")):
        bag.add_topic(topic, msgtype)
    bag.open()
    bag.write("/tf_static", TF_T0 - 10**9, store.serialize_cdr(
        tf(transforms=[transform(store, "base_link", "camera", 0, *camera_in_base())]), "tf2_msgs/msg/TFMessage"))
    for t in range(TF_STEPS):
        ns = TF_T0 + t * PERIOD_NS
        moving = [transform(store, "base_link", "arm", ns, *arm_in_base(t))]
        if t % 2 == 0 and (gap_after is None or t <= gap_after):
            moving.append(transform(store, "/arm", "tool", ns, *tool_in_arm(t)))  # a leading slash, as tf1 wrote
        bag.write("/tf", ns, store.serialize_cdr(tf(transforms=moving), "tf2_msgs/msg/TFMessage"))
        cmd = store.types["std_msgs/msg/Float64MultiArray"](
            layout=store.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0), data=np.array([0.1]))
        bag.write("/cmd", ns, store.serialize_cdr(cmd, "std_msgs/msg/Float64MultiArray"))
    bag.close()
    return path




# A vendor arm whose state type is defined only in its bags (acme_msgs is no package here).
ACME_ARM_STATE = "std_msgs/Header header\nstring[] joint_names\nfloat64[] q\nfloat64[] dq\nuint8 mode\n"
ACME_SPEC = """
version: 1
task: acme_arm
rate_hz: 50
observation:
  - topic: /arm/state
    type: acme_msgs/msg/ArmState
    names: joint_names
    joints: [shoulder, elbow, wrist]
    fields: [q, dq]
action:
  topic: /arm/command
  type: std_msgs/msg/Float64MultiArray
  size: 3
  low: [-1, -1, -1]
  high: [1, 1, 1]
episodes: {from: per_bag}
"""


def write_acme_mcap(path, steps=2000, compression="none", chunk_size=768 << 10):
    """A short acme arm recording written the way rosbag2's mcap writer writes: chunks of
    ``chunk_size`` (768 KiB, rosbag2's default; so ``steps`` 2000 sits in one chunk), the
    schemas with the full ros2msg text (dependencies after lines of '='). Returns the
    (log time, topic) of every message, in file order."""
    from mcap.writer import CompressionType, Writer

    store = msgtypes.store_with({"acme_msgs/msg/ArmState": ACME_ARM_STATE})
    T = store.types
    written = []
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=chunk_size, compression=CompressionType[compression.upper()])
        writer.start("ros2", "test")
        channels = {}
        for topic, msgtype in (("/arm/state", "acme_msgs/msg/ArmState"), ("/arm/command", "std_msgs/msg/Float64MultiArray")):
            schema = writer.register_schema(msgtype, "ros2msg", store.generate_msgdef(msgtype)[0].encode())
            channels[topic] = writer.register_channel(topic, "cdr", schema)
        for t in range(steps):
            ns = T0 + t * PERIOD_NS
            state = T["acme_msgs/msg/ArmState"](
                header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                                frame_id="base"),
                joint_names=["wrist", "shoulder", "elbow"], q=np.array([0.001 * t, 1.0, 2.0]),
                dq=np.array([0.5, -0.5, 0.0]), mode=2)
            cmd = T["std_msgs/msg/Float64MultiArray"](layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                                                      data=np.array([0.1, 0.2, 0.3]) * (t % 7) / 7)
            for topic, msg, msgtype, at in (("/arm/state", state, "acme_msgs/msg/ArmState", ns),
                                            ("/arm/command", cmd, "std_msgs/msg/Float64MultiArray", ns + 1000)):
                writer.add_message(channels[topic], at, bytes(store.serialize_cdr(msg, msgtype)), at, len(written))
                written.append((at, topic))
        writer.finish()
    return written
