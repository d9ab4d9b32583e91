# Source me: the venv, the colcon workspace, and safe DDS discovery defaults.
_EMS_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
source "$_EMS_ROOT/.venv/bin/activate"
export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
# colcon's setup script reads unset variables: allow that while it runs, even under `set -u`.
case $- in *u*) _EMS_NOUNSET=1; set +u ;; *) _EMS_NOUNSET= ;; esac
# shellcheck disable=SC1091
source "$_EMS_ROOT/ros2_ws/install/local_setup.bash"
[ -n "$_EMS_NOUNSET" ] && set -u
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
# the `ems` command (installed where `ros2 run ems_bringup ems` would find it)
export PATH="$_EMS_ROOT/ros2_ws/install/ems_bringup/lib/ems_bringup:$PATH"
unset _EMS_ROOT _EMS_NOUNSET
