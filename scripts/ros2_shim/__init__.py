"""A `ros2` command for environments without ROS 2's command line.

ROS 2 Jazzy installs here from PyPI wheels, and PyPI has neither ros2cli nor
rosbag2, so `ros2 run`, `ros2 bag play` and `ros2 topic echo` would be
"command not found". `make setup` installs this package as `.venv/bin/ros2`
only when no real `ros2` is on the PATH, and at run time it hands over to a
real one found on the PATH: it never shadows ros2cli.

It holds the verbs this suite's users need, with ros2cli's syntax and output
(Jazzy, ros2cli 0.32): run; topic list/echo/hz/info; bag info/play/record
(on oil_nodes' replay and record executables); param get/set; lifecycle
get/set; service call; action send_goal. There is no daemon: each command
discovers the graph itself and waits for what it needs (a topic's publisher,
a node's services).
"""
