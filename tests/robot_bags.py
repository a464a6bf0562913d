"""Bags shaped like a real robot's logs, written for the tests (shared by unit and integration tests)."""

import numpy as np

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


