"""Task plugins and robot descriptions (oil_nodes.sim.plugins, oil_nodes.sim.robot), in-process:
a user's package found through its entry point, any MJCF behind a robot description, the Panda."""

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import REPO
from oil_nodes.sim import evaluate, make_demonstrator, make_task, random_policy
from oil_nodes.sim.arm import ARM_JOINTS, PandaPush
from oil_nodes.sim.evaluate import run_episode
from oil_nodes.sim.plugins import BUILTIN, task_names, task_plugin
from oil_nodes.sim.robot import CommandError, RobotDescriptionError
from oil_nodes.sim.tasks import TASKS, GymnasiumTask
from user_task_package import write_user_package


@pytest.fixture
def user_package(tmp_path, monkeypatch):
    root = write_user_package(tmp_path / "site")
    monkeypatch.syspath_prepend(str(root))
    monkeypatch.delitem(sys.modules, "slider_task", raising=False)  # this test's copy, not an earlier one's
    return root


def test_builtin_tasks_are_plugins_of_the_entry_point_group():
    assert set(TASKS) | {"panda_push"} == set(BUILTIN)
    for name in TASKS:
        assert issubclass(task_plugin(name), GymnasiumTask) and task_plugin(name).name == name
    assert task_plugin("panda_push") is PandaPush
    with pytest.raises(KeyError, match="unknown task 'nope'.*oil_nodes.tasks"):
        task_plugin("nope")


def test_a_users_package_adds_a_task_through_its_entry_point(user_package):
    assert "slider_reach" in task_names()
    task = make_task("slider_reach")
    # The robot description says [wrist, slide]; JointState follows the MJCF's order.
    assert task.joint_names == ("slide", "wrist")
    task.reset(3)
    first = task.observation()
    task.reset(3)
    np.testing.assert_array_equal(task.observation(), first)  # one seed, one episode
    task.reset(4)
    assert task.observation()[-1] != first[-1]  # the target moves with the seed
    while not task.done:
        obs = task.observation()
        result = task.step([obs[-1], 0.0])  # servo straight to the target
    assert result.terminated and result.success and task.steps < 40
    (parent, child, pos, _), (parent2, child2, pos2, _) = task.tf_transforms()
    assert (parent, child, parent2, child2) == ("world", "carriage", "carriage", "tool")
    assert pos[0] == pytest.approx(task.data.qpos[0]) and pos2 == pytest.approx([0, 0, 0.05])


def test_a_task_registered_twice_is_an_error_naming_both(user_package):
    other = user_package / "other-0.1.dist-info"
    other.mkdir()
    (other / "METADATA").write_text("Metadata-Version: 2.1\nName: other\nVersion: 0.1\n")
    (other / "entry_points.txt").write_text("[oil_nodes.tasks]\nslider_reach = other_pkg:Slider\n")
    both = (r"slider_reach. is registered twice: (?=.*slider_task:SliderReach \(entry point of slider-task\))"
            r"(?=.*other_pkg:Slider \(entry point of other\))")
    with pytest.raises(ValueError, match=both):
        task_plugin("slider_reach")


def test_trajectory_commands_are_checked_by_joint_name(user_package):
    task = make_task("slider_reach")
    point = SimpleNamespace(positions=[0.1, 0.2], velocities=[], effort=[])
    traj = lambda names: SimpleNamespace(joint_names=names, points=[point])  # noqa: E731
    np.testing.assert_array_equal(task.command_vector("/slider/joint_trajectory", traj(["wrist", "slide"])),
                                  [0.2, 0.1])  # by name, into the spec's order
    with pytest.raises(CommandError, match=r"\['elbow'\] are not joints this robot commands"):
        task.command_vector("/slider/joint_trajectory", traj(["slide", "elbow"]))
    with pytest.raises(CommandError, match=r"missing \['wrist'\]"):
        task.command_vector("/slider/joint_trajectory", SimpleNamespace(joint_names=["slide"], points=[point]))
    # Forward command: one value per command.actuators, in that order.
    np.testing.assert_array_equal(task.command_vector("/slider/commands", SimpleNamespace(data=[0.3, -1.0])),
                                  [0.3, -1.0])
    with pytest.raises(CommandError, match="3 values, the robot's command has 2"):
        task.command_vector("/slider/commands", SimpleNamespace(data=[0.0, 0.0, 0.0]))


def test_serialized_commands_are_read_and_checked_as_their_messages(user_package):
    """A raw subscription's bytes: a one-point trajectory read by offsets, a longer one in full, each
    checked by joint name as a message is; bytes that are no message are refused naming the topic."""
    from oil_nodes.msgtypes import typestore

    ts, task = typestore(), make_task("slider_reach")
    T, empty = ts.types, np.zeros(0)

    def trajectory(names, *positions):
        points = [T["trajectory_msgs/msg/JointTrajectoryPoint"](np.array(p), empty, empty, empty,
                                                                T["builtin_interfaces/msg/Duration"](k, 0))
                  for k, p in enumerate(positions)]
        header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](0, 0), frame_id="")
        msg = T["trajectory_msgs/msg/JointTrajectory"](header=header, joint_names=names, points=points)
        return bytes(ts.serialize_cdr(msg, "trajectory_msgs/msg/JointTrajectory"))

    topic = "/slider/joint_trajectory"
    for k in range(2):  # the second read is by offsets alone
        np.testing.assert_array_equal(task.command_vector(topic, trajectory(["wrist", "slide"], [0.1, 0.2 + k])),
                                      [0.2 + k, 0.1])
    np.testing.assert_array_equal(task.command_vector(topic, trajectory(["slide", "wrist"], [0.1, 0.2])), [0.1, 0.2])
    np.testing.assert_array_equal(task.command_vector(topic, trajectory(["wrist", "slide"], [0.3, 0.4], [0.0, 0.0])),
                                  [0.4, 0.3])  # the first of two points
    with pytest.raises(CommandError, match=r"\['elbow'\] are not joints this robot commands"):
        task.command_vector(topic, trajectory(["slide", "elbow"], [0.1, 0.2]))
    with pytest.raises(CommandError, match="/slider/joint_trajectory: not a trajectory_msgs/msg/JointTrajectory"):
        task.command_vector(topic, trajectory(["wrist", "slide"], [0.1, 0.2])[:-6])
    forward = bytes(ts.serialize_cdr(T["std_msgs/msg/Float64MultiArray"](
        layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0), data=np.array([0.3, -1.0])),
        "std_msgs/msg/Float64MultiArray"))
    np.testing.assert_array_equal(task.command_vector("/slider/commands", forward), [0.3, -1.0])


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace("robot: slider", "robot: slider\nspeed: 3"), r"slider.robot.yaml: speed: unknown key"),
    (lambda t: t.replace("[wrist, slide]", "[wrist, slide, elbow]"), r"joints: \['elbow'\] not in the MJCF"),
    (lambda t: t.replace("mode: position", "mode: torque"),
     "command.mode is torque, but actuator slide_servo is a position actuator"),
    (lambda t: t.replace("slide_servo, wrist_servo", "slide_servo, grip"), r"command.actuators: \['grip'\]"),
    (lambda t: t.replace("bodies: [carriage, tool]", "bodies: [carriage, hand]"), r"tf.bodies: \['hand'\]"),
    (lambda t: t.replace("physics_steps: 2", "physics_steps: 0"), "physics_steps: expected an integer >= 1"),
    (lambda t: t.replace("mjcf: slider.xml", "mjcf: {package: no_such_package_here, file: a.xml}"),
     "package 'no_such_package_here' is not installed"),
])
def test_a_bad_robot_description_names_the_file_and_key(user_package, edit, match):
    path = user_package / "slider_task" / "slider.robot.yaml"
    path.write_text(edit(path.read_text()))
    with pytest.raises(RobotDescriptionError, match=match):
        make_task("slider_reach")


def test_panda_joint_state_follows_the_mjcf_and_the_mjcf_is_the_packages():
    import mujoco

    from oil_nodes.sim.robot import resolve_package_uris

    task = make_task("panda_push")
    robot = task.robot
    model = mujoco.MjModel.from_xml_string(robot.mjspec().to_xml())
    in_model = [model.joint(j).name for j in range(model.njnt) if model.joint(j).name in robot.joints]
    assert list(task.joint_names) == in_model and task.joint_names[:7] == ARM_JOINTS
    assert len(task.joint_names) == 9  # 7 arm joints plus the two fingers
    # The meshes and the chain are gymnasium-robotics' files, in place.
    import gymnasium_robotics

    resolved = resolve_package_uris(robot.mjcf.read_text(), robot.mjcf)
    assert "package://" not in resolved and str(Path(gymnasium_robotics.__file__).resolve().parent) in resolved
    assert not list((REPO / "src").rglob("*.stl"))
    assert task.dt == pytest.approx(0.04) and task.spec.rate_hz == 25
    assert [child for _, child, _, _ in task.tf_transforms()][:2] == ["panda0_link0", "panda0_link1"]


def test_a_tasks_tf_objects_must_be_bodies_of_its_scene():
    class Misnamed(PandaPush):
        tf_objects = ("block", "blocks")

    with pytest.raises(RobotDescriptionError, match=r"tf_objects: \['blocks'\]"):
        Misnamed.make()


def test_panda_expert_pushes_the_block_home_and_the_levels_grade():
    task = make_task("panda_push")
    rows = {}
    for level in ("expert", "biased", "random"):
        demo = make_demonstrator("panda_push", level)
        episodes = []
        for seed in range(4):
            episodes.append((run_episode(task, demo, seed).return_, task.succeeded))
        rows[level] = np.mean(episodes, axis=0)  # (mean return, success rate)
    assert rows["expert"][1] == 1.0, rows  # every block within 3 cm of its goal
    assert rows["biased"][1] <= 0.25 and rows["random"][1] <= 0.25, rows
    assert rows["expert"][0] > rows["biased"][0] > rows["random"][0], rows
    uniform = evaluate(task, random_policy(task), 4).mean
    assert task.normalized_score(rows["expert"][0]) > 90 and task.normalized_score(uniform) < 10


def test_the_committed_arm_corpora_ingest_with_their_labels_and_joint_trajectory_commands(tmp_path):
    import mujoco

    from oil_nodes.dataset import Dataset
    from oil_nodes.ingest import ingest
    from oil_nodes.sim.corpora import plan
    from oil_nodes.sim.tasks import config_path

    for corpus in ("mixed", "history"):
        ingest([REPO / "bags" / f"panda_push_{corpus}_mcap"], config_path("panda_push"), tmp_path / f"{corpus}.oilds")
        ds = Dataset.load(tmp_path / f"{corpus}.oilds")
        planned = plan("panda_push", corpus)
        assert ds.num_episodes == len(planned)
        assert ds.labels().count("expert") == sum(p.label == "expert" for p in planned)
        assert ds.spec.action.type == "trajectory_msgs/msg/JointTrajectory" and ds.spec.action_dim == 7
        assert ds.spec.obs_dim == 21
    # The wrist's position came over /tf (sim_bridge -> record -> ingest's frame composition); it is
    # the forward kinematics of the joint positions beside it, as the in-process task computes it.
    task = make_task("panda_push")
    names = ds.spec.observation_names()
    q = ds.observations[:, [names.index(f"/joint_states/position/{j}") for j in ARM_JOINTS]]
    wrist = ds.observations[:, [names.index(f"/tf/world/panda0_link7/position.{a}") for a in "xyz"]]
    for k in range(0, len(ds), 97):
        task.data.qpos[[task.model.joint(j).qposadr[0] for j in ARM_JOINTS]] = q[k]
        mujoco.mj_kinematics(task.model, task.data)
        np.testing.assert_allclose(wrist[k], task.data.body("panda0_link7").xpos, atol=1e-9)
    assert task.observation().shape == (21,)
