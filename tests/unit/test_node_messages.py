"""The messages the nodes serialize themselves (nodes/simmsgs.py, nodes/rosmsg.CommandBytes): each
reads back through rclpy as the message object it stands for."""

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from tf2_msgs.msg import TFMessage

from oil_nodes.nodes.rosmsg import CommandBytes, time_msg
from oil_nodes.nodes.simmsgs import state_messages
from oil_nodes.sim.tasks import config_path, make_task
from oil_nodes.spec import MessageError, TaskSpec


@pytest.mark.parametrize("name", ["panda_push", "hopper"])
def test_a_steps_joint_states_and_tf_read_back_as_the_simulation_stands(name):
    task = make_task(name)
    task.reset(4)
    for _ in range(3):
        task.step(np.full(task.spec.action_dim, 0.1))
    for step in range(2):  # the second fill of the same template
        messages = dict(state_messages(task, 7_000_000_123 + step))
        js = deserialize_message(messages["/joint_states"], JointState)
        names, pos, vel, eff = task.joint_state()
        assert list(js.name) == list(names) and (js.header.stamp.sec, js.header.stamp.nanosec) == (7, 123 + step)
        np.testing.assert_array_equal(js.position, pos)
        np.testing.assert_array_equal(js.velocity, vel)
        np.testing.assert_array_equal(js.effort, eff)
    if name == "panda_push":  # the task's objects follow the arm's links on /tf, in the world frame
        tf = deserialize_message(messages["/tf"], TFMessage)
        assert [(t.header.frame_id, t.child_frame_id) for t in tf.transforms][-2:] == [("world", "block"), ("world", "goal")]
        block = tf.transforms[-2].transform.translation
        np.testing.assert_array_equal([block.x, block.y, block.z], task.data.body("block").xpos)


def spec_with_action(action: dict) -> TaskSpec:
    spec = TaskSpec.load(config_path("reacher")).to_dict()
    spec["action"] = action
    return TaskSpec.from_dict(spec)


@pytest.mark.parametrize("spec", [
    TaskSpec.load(config_path("panda_push")),  # a one-point JointTrajectory
    TaskSpec.load(config_path("reacher")),  # Float64MultiArray
    spec_with_action({"topic": "/cmd", "type": "sensor_msgs/msg/JointState", "joints": ["joint0", "joint1"],
                      "fields": ["position", "velocity"], "low": [-1] * 4, "high": [1] * 4}),  # stamped
    spec_with_action({"topic": "/cmd_vel", "type": "geometry_msgs/msg/Twist", "fields": ["linear.x", "angular.z"],
                      "low": [-1, -1], "high": [1, 1]}),  # dotted fields: from the object
], ids=["trajectory", "array", "stamped", "dotted"])
def test_a_command_serialized_from_its_template_is_the_message_object(spec):
    command = CommandBytes(spec)
    assert (command.template is not None) == (spec.action.type != "geometry_msgs/msg/Twist")
    rng = np.random.default_rng(0)
    for k in range(3):
        action, stamp = rng.uniform(-1, 1, spec.action.dim), time_msg(5_000_000_000 + k)
        got = deserialize_message(command(action, stamp), command.command_class)
        assert got == deserialize_message(serialize_message(command.message(action, stamp)), command.command_class)
        np.testing.assert_allclose(spec.action_vector(got), action)
    with pytest.raises(MessageError, match="shape"):
        command(np.zeros(spec.action.dim + 1))
