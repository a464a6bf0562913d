"""The `ros2` shim's message text: YAML as ros2cli prints it, and request fields from YAML with named errors."""

import sys

import pytest
from nav_msgs.msg import Odometry
from std_msgs.msg import Float64MultiArray, Header
from trajectory_msgs.msg import JointTrajectory

from conftest import REPO

sys.path.insert(0, str(REPO / "scripts"))
from ros2_shim.msgyaml import fill, to_yaml  # noqa: E402


def test_messages_print_as_block_yaml_in_field_order():
    text = to_yaml(Float64MultiArray(data=[0.5, -2.0]))
    assert text == "layout:\n  dim: []\n  data_offset: 0\ndata:\n- 0.5\n- -2.0\n"


def test_long_arrays_and_strings_are_truncated_unless_asked():
    msg = Odometry()
    msg.header.frame_id = "x" * 10
    text = to_yaml(msg, truncate_length=4)
    assert "frame_id: xxxx..." in text
    assert text.count("  - 0.0") == 8 and "  - '...'" in text  # two covariances of 36, cut at 4
    assert to_yaml(msg).count("  - 0.0") == 72


def test_fill_sets_nested_fields_and_sequences_of_messages():
    traj = fill(JointTrajectory(), {"joint_names": ["a", "b"], "points": [{"positions": [1, 2],
                                                                             "time_from_start": {"nanosec": 20}}]})
    assert traj.points[0].positions.tolist() == [1.0, 2.0] and traj.points[0].time_from_start.nanosec == 20
    header = fill(Header(), {"frame_id": 3, "stamp": {"sec": 2.0}})  # coerced to the field's type, as ros2cli
    assert header.frame_id == "3" and header.stamp.sec == 2


@pytest.mark.parametrize("values, where", [({"stamp": {"bogus": 1}}, "stamp.bogus"), ({"stamp": {"sec": "x"}}, "stamp.sec"),
                                           ({"stamp": 5}, "stamp")])
def test_bad_values_name_the_field(values, where):
    with pytest.raises(ValueError, match=where.replace(".", r"\.")):
        fill(Header(), values)
