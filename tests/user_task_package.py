"""A user's own task package, outside this repository, written into a test's tmp_path.

``write_user_package(root)`` writes an installed distribution as pip leaves one in
site-packages: the module ``slider_task`` (a ``RobotTask`` plugin, its MJCF, robot
description and task spec beside it) and ``slider_task-0.1.dist-info`` whose
``entry_points.txt`` registers ``slider_reach`` in the group ``oil_nodes.tasks``.
With ``root`` on PYTHONPATH, importlib.metadata finds it like any installed package.

The robot: a carriage on a slide (``slide``, position servo) carrying a wrist hinge
(``wrist``); the robot description lists the joints as [wrist, slide], the model
order is [slide, wrist], and JointState must follow the model. The task: move the
carriage to a target x drawn from the seed (a mocap body the task adds to the
scene); success within 1 cm ends the episode.
"""

from pathlib import Path

MODULE = '''"""A user's task: a carriage reaches a target position."""
from oil_nodes.sim.robot import RobotTask
from oil_nodes.sim.tasks import ExtraTopic


def _target(sim):
    return {"point.x": float(sim.data.mocap_pos[0, 0])}


class SliderReach(RobotTask):
    robot = "slider.robot.yaml"
    spec = "slider.yaml"
    max_episode_steps = 40
    random_return = -10.0
    expert_return = -1.0
    extras = (ExtraTopic("/slider/target", "geometry_msgs/msg/PointStamped", _target),)

    def scene(self, spec):
        body = spec.worldbody.add_body(name="target", mocap=True, pos=[0.2, 0, 0])
        body.add_geom(size=[0.01, 0, 0], contype=0, conaffinity=0)

    def reset(self, sim, rng):
        sim.data.mocap_pos[0, 0] = rng.uniform(-0.3, 0.3)

    def error(self, sim):
        return abs(float(sim.data.qpos[0] - sim.data.mocap_pos[0, 0]))

    def reward(self, sim, action):
        return -self.error(sim)

    def success(self, sim):
        return self.error(sim) < 0.01
'''

MJCF = '''<mujoco model="slider">
  <worldbody>
    <body name="carriage">
      <joint name="slide" type="slide" axis="1 0 0" range="-0.5 0.5" damping="5"/>
      <geom type="box" size="0.02 0.02 0.02" mass="0.5"/>
      <body name="tool" pos="0 0 0.05">
        <joint name="wrist" type="hinge" axis="0 0 1" damping="0.1"/>
        <geom type="capsule" fromto="0 0 0 0.05 0 0" size="0.005" mass="0.05"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="slide_servo" joint="slide" kp="50" ctrlrange="-0.5 0.5"/>
    <position name="wrist_servo" joint="wrist" kp="1" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
'''

ROBOT = '''robot: slider
mjcf: slider.xml
joints: [wrist, slide]
command:
  mode: position
  actuators: [slide_servo, wrist_servo]
  forward_topic: /slider/commands
  trajectory_topic: /slider/joint_trajectory
tf: {frame: world, bodies: [carriage, tool]}
control_rate_hz: 50
physics_steps: 2
'''

SPEC = '''version: 1
task: slider_reach
rate_hz: 50
observation:
  - topic: /joint_states
    type: sensor_msgs/msg/JointState
    joints: [slide, wrist]
    fields: [position, velocity]
  - topic: /slider/target
    type: geometry_msgs/msg/PointStamped
    fields: [point.x]
    max_age_s: null
action:
  topic: /slider/joint_trajectory
  type: trajectory_msgs/msg/JointTrajectory
  joints: [slide, wrist]
  fields: [positions]
  low: [-0.5, -3.0]
  high: [0.5, 3.0]
reward: {topic: /reward, type: std_msgs/msg/Float64}
episodes: {from: episode_events, topic: /episode}
'''


def write_user_package(root: Path) -> Path:
    """Write the package under ``root`` (put ``root`` on sys.path / PYTHONPATH); returns ``root``."""
    pkg = root / "slider_task"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(MODULE)
    (pkg / "slider.xml").write_text(MJCF)
    (pkg / "slider.robot.yaml").write_text(ROBOT)
    (pkg / "slider.yaml").write_text(SPEC)
    dist = root / "slider_task-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: slider-task\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[oil_nodes.tasks]\nslider_reach = slider_task:SliderReach\n")
    return root
