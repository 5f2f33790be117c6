# vkd activation hook, sourced at the end of .venv/bin/activate (installed by `make setup`).
# It overlays the colcon workspace so the ament index (AMENT_PREFIX_PATH) and the
# lib/<pkg>/<exe> layout used by `ros2 run` are visible, and keeps DDS discovery on this host.
_vkd_install="__VKD_WS_INSTALL__"
case $- in *u*) _vkd_nounset=1; set +u ;; *) _vkd_nounset= ;; esac  # colcon's scripts read unset variables
if [ -n "${BASH_VERSION:-}" ] && [ -f "$_vkd_install/local_setup.bash" ]; then
    . "$_vkd_install/local_setup.bash"
elif [ -n "${ZSH_VERSION:-}" ] && [ -f "$_vkd_install/local_setup.zsh" ]; then
    . "$_vkd_install/local_setup.zsh"
elif [ -f "$_vkd_install/local_setup.sh" ]; then
    COLCON_CURRENT_PREFIX="$_vkd_install" . "$_vkd_install/local_setup.sh"
fi
[ -n "$_vkd_nounset" ] && set -u
unset _vkd_install _vkd_nounset
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
