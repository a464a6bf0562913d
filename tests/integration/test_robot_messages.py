"""policy_server on a real robot's messages, over real DDS: an arm commanded as ros2_control's
joint_trajectory_controller takes it, and a tool pose from /tf and /tf_static."""

from geometry_msgs.msg import TransformStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosutil import ros_node, spin_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from tf2_msgs.msg import TFMessage
from trajectory_msgs.msg import JointTrajectory

from oil_nodes import procs
from oil_nodes.ingest import ingest
from oil_nodes.train import train
from robot_bags import ARM_TRAJECTORY_SPEC, TF_SPEC, write_tf_bag, write_trajectory_bag

RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def test_policy_server_sends_one_trajectory_point_a_period_ahead(tmp_path, ros_domain):
    spec = tmp_path / "arm.yaml"
    spec.write_text(ARM_TRAJECTORY_SPEC)
    ingest([write_trajectory_bag(tmp_path / "arm_bag")], spec, tmp_path / "arm.oilds")
    checkpoint = train(tmp_path / "arm.oilds", "bc", tmp_path / "arm.safetensors", {"steps": 50})["checkpoint"]
    server = procs.start("policy_server", {"checkpoint": str(checkpoint)}, tmp_path / "policy_server.log")
    try:
        with ros_node("arm", ros_domain) as (node, executor):
            state = node.create_publisher(JointState, "/joint_states", RELIABLE)
            got = []
            node.create_subscription(JointTrajectory, "/arm_controller/joint_trajectory", got.append, RELIABLE)

            def send():
                js = JointState(name=["elbow", "shoulder"], position=[0.3, -0.1], velocity=[0.0, 0.0])
                js.header.stamp = node.get_clock().now().to_msg()
                state.publish(js)

            assert spin_until(executor, lambda: bool(got), 120.0, step=send), (tmp_path / "policy_server.log").read_text()
    finally:
        procs.stop(server)
    msg = got[-1]
    assert list(msg.joint_names) == ["shoulder", "elbow"] and len(msg.points) == 1
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (0, 0)  # start now
    point = msg.points[0]
    assert (point.time_from_start.sec, point.time_from_start.nanosec) == (0, 20_000_000)  # one period at 50 Hz
    assert len(point.positions) == 2 and all(-2.0 <= p <= 2.0 for p in point.positions)


def test_policy_server_acts_on_a_frame_from_tf_and_tf_static(tmp_path, ros_domain):
    spec = tmp_path / "tf_arm.yaml"
    spec.write_text(TF_SPEC)
    ingest([write_tf_bag(tmp_path / "tf_bag")], spec, tmp_path / "tf.oilds")
    checkpoint = train(tmp_path / "tf.oilds", "bc", tmp_path / "tf.safetensors", {"steps": 50})["checkpoint"]
    latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    with ros_node("robot", ros_domain) as (node, executor):
        # The static frame goes out once, before the server starts: it must still reach it (latched).
        static = node.create_publisher(TFMessage, "/tf_static", latched)
        static.publish(TFMessage(transforms=[frame(node, "base_link", "camera", z=1.0)]))
        server = procs.start("policy_server", {"checkpoint": str(checkpoint)}, tmp_path / "policy_server.log")
        try:
            moving = node.create_publisher(TFMessage, "/tf", RELIABLE)
            got = []
            node.create_subscription(Float64MultiArray, "/cmd", got.append, RELIABLE)

            def send():
                moving.publish(TFMessage(transforms=[frame(node, "base_link", "arm", x=0.1),
                                                     frame(node, "arm", "tool", x=0.5)]))

            assert spin_until(executor, lambda: bool(got), 120.0, step=send), (tmp_path / "policy_server.log").read_text()
        finally:
            procs.stop(server)
    assert len(got[-1].data) == 1 and -1.0 <= got[-1].data[0] <= 1.0


def frame(node, parent, child, x=0.0, z=0.0):
    t = TransformStamped()
    t.header.stamp, t.header.frame_id, t.child_frame_id = node.get_clock().now().to_msg(), parent, child
    t.transform.translation.x, t.transform.translation.z, t.transform.rotation.w = x, z, 1.0
    return t
