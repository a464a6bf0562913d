from glob import glob

from setuptools import find_packages, setup

package_name = "oil_nodes"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/config/robots", glob("config/robots/*")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="oil developers",
    maintainer_email="oil@example.com",
    description="Learn robot policies from rosbag2 logs, serve them on ROS topics, check them in MuJoCo.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "collect = oil_nodes.nodes.collect:main",
            "corpora = oil_nodes.nodes.corpora:main",
            "demonstrator = oil_nodes.nodes.demonstrator:main",
            "export = oil_nodes.nodes.export:main",
            "import = oil_nodes.nodes.dataset_import:main",
            "ingest = oil_nodes.nodes.ingest:main",
            "policy_server = oil_nodes.nodes.policy_server:main",
            "rank = oil_nodes.nodes.rank:main",
            "record = oil_nodes.nodes.record:main",
            "replay = oil_nodes.nodes.replay:main",
            "sim_bridge = oil_nodes.nodes.sim_bridge:main",
            "spec_check = oil_nodes.nodes.spec_check:main",
            "trainer = oil_nodes.nodes.trainer:main",
        ],
        # Simulated tasks (oil_nodes.sim.plugins): a user's package adds its own to this group.
        "oil_nodes.tasks": [
            "reacher = oil_nodes.sim.tasks:Reacher",
            "reacher_camera = oil_nodes.sim.tasks:ReacherCamera",
            "inverted_double_pendulum = oil_nodes.sim.tasks:InvertedDoublePendulum",
            "hopper = oil_nodes.sim.tasks:Hopper",
            "walker2d = oil_nodes.sim.tasks:Walker2d",
            "halfcheetah = oil_nodes.sim.tasks:HalfCheetah",
            "ant = oil_nodes.sim.tasks:Ant",
            "panda_push = oil_nodes.sim.arm:PandaPush",
        ],
    },
)
