"""`record` killed outright (SIGKILL, as by power loss or the OOM killer) mid-recording, over
real DDS: the bag it leaves in .<output>.partial/ is read by `ingest --recover`, every message
recorded up to its last flush."""

import signal

import pytest
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosutil import ros_node, spin_until
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from oil_nodes import procs
from oil_nodes.dataset import Dataset
from oil_nodes.ingest import IngestError, format_report, ingest
from robot_bags import ARM_TRAJECTORY_SPEC

RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
STEPS = 100  # 2 s at 50 Hz


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_killed_recorder_leaves_a_bag_that_recover_reads(tmp_path, ros_domain, storage):
    spec = tmp_path / "arm.yaml"
    spec.write_text(ARM_TRAJECTORY_SPEC)
    log = tmp_path / "record.log"
    recorder = procs.start("record", {"output": str(tmp_path / "run"), "spec": str(spec), "storage": storage}, log)
    try:
        with ros_node("arm", ros_domain) as (node, executor):
            state = node.create_publisher(JointState, "/joint_states", RELIABLE)
            command = node.create_publisher(JointTrajectory, "/arm_controller/joint_trajectory", RELIABLE)
            assert spin_until(executor, lambda: state.get_subscription_count() and command.get_subscription_count(),
                              60.0), log.read_text()
            for t in range(STEPS):
                js = JointState(name=["elbow", "shoulder"], position=[0.01 * t, -0.01 * t], velocity=[0.5, -0.5])
                js.header.stamp = node.get_clock().now().to_msg()
                state.publish(js)
                # Stamped as its state: the samples then align by stamp, not by the receive times that a
                # loaded recorder jitters (two commands in one 20 ms slot cost a sample each).
                trajectory = JointTrajectory(joint_names=["elbow", "shoulder"], points=[JointTrajectoryPoint(
                    positions=[0.02 * t, -0.01 * t], time_from_start=js.header.stamp.__class__(sec=0, nanosec=20_000_000))])
                trajectory.header.stamp = js.header.stamp
                command.publish(trajectory)
                executor.spin_once(timeout_sec=0.02)
            spin_until(executor, lambda: False, 1.5)  # past the recorder's flush period (0.5 s)
        recorder.send_signal(signal.SIGKILL)
        recorder.wait(timeout=10)
    finally:
        procs.stop(recorder)
    assert not (tmp_path / "run").exists()  # no bag under the final name: it never finished
    partial = tmp_path / ".run.partial"
    with pytest.raises(IngestError, match=r"the recording did not finish.*`ingest --recover`"):
        ingest([partial], spec, tmp_path / "x.oilds")
    report = ingest([partial], spec, tmp_path / "x.oilds", recover=True)
    rec = report["recovered"][0]
    assert rec["messages_read"] == 2 * STEPS, format_report(report)  # every message, reliable and flushed
    data = Dataset.load(tmp_path / "x.oilds")
    assert len(data) >= STEPS - 10 and data.observations[-1, 0] == pytest.approx(-0.01 * (STEPS - 1), abs=0.05), \
        format_report(report)
