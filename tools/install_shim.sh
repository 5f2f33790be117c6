#!/usr/bin/env bash
# Installs vkd's small `ros2` command into the venv, unless a real ros2cli is present,
# and hooks the workspace overlay into the venv's activate script. Idempotent.
set -euo pipefail
venv="${1:?usage: install_shim.sh VENV}"
root="$(cd "$(dirname "$0")/.." && pwd)"
activate="$venv/bin/activate"
marker="# >>> vkd workspace overlay >>>"

# 1. The ros2 command: a real ros2cli (sourced /opt/ros/jazzy, or installed in the venv) wins.
real_ros2=""
if "$venv/bin/python" -c "import ros2cli" 2>/dev/null; then
    real_ros2="ros2cli in the venv"
else
    while IFS= read -r candidate; do
        if [ "$candidate" != "$(cd "$venv/bin" && pwd)/ros2" ]; then real_ros2="$candidate"; break; fi
    done < <(type -ap ros2 2>/dev/null || true)
fi
if [ -n "$real_ros2" ]; then
    echo "vkd: using the real ROS 2 CLI ($real_ros2); not installing the vkd ros2 command"
    rm -f "$venv/bin/ros2"
else
    { echo "#!$(cd "$venv" && pwd)/bin/python"; tail -n +2 "$root/tools/ros2"; } > "$venv/bin/ros2"
    chmod +x "$venv/bin/ros2"
    echo "vkd: installed $venv/bin/ros2 (ros2 run; ros2cli is not available from the package index)"
fi

# 2. The activate hook (replaced as a block, so re-running never duplicates it).
if grep -qF "$marker" "$activate"; then
    sed -i "/$marker/,/# <<< vkd workspace overlay <<</d" "$activate"
fi
{
    echo "$marker"
    sed "s|__VKD_WS_INSTALL__|$root/ros2_ws/install|" "$root/tools/activate_hook.sh"
    echo "# <<< vkd workspace overlay <<<"
} >> "$activate"
