# Source this to use the oil workspace from a shell:  . scripts/env.sh
# It activates .venv (ROS 2 Jazzy from PyPI), overlays ros2_ws/install, and
# keeps DDS discovery on this machine.
_oil_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)"
export VIRTUAL_ENV="$_oil_root/.venv"
export PATH="$VIRTUAL_ENV/bin:$PATH"
# The venv is a ROS prefix: its share/ament_index and lib/ hold the ROS packages.
export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export CMAKE_PREFIX_PATH="$VIRTUAL_ENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
# Fast DDS multicasts discovery on every interface by default; never leave loopback.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export PYTHONUNBUFFERED=1
# Headless offscreen rendering (camera tasks): EGL uses the GPU where there is one and
# Mesa's llvmpipe otherwise; MUJOCO_GL=osmesa (libosmesa6) is the software alternative.
export MUJOCO_GL="${MUJOCO_GL:-egl}"
if [ -f "$_oil_root/ros2_ws/install/local_setup.bash" ] && [ -n "${BASH_VERSION:-}" ]; then
  # colcon's scripts read unset variables; relax nounset while they run.
  _oil_u=$(set +o | grep nounset); set +u
  COLCON_CURRENT_PREFIX="$_oil_root/ros2_ws/install" . "$_oil_root/ros2_ws/install/local_setup.bash"
  eval "$_oil_u"; unset _oil_u
fi
unset _oil_root
