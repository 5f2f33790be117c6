#!/usr/bin/env bash
# Installs vkd's small `ros2` command into the venv (its verbs stay in tools/ros2verbs/), unless a real ros2cli is present,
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
        [ "$candidate" = "$(cd "$venv/bin" && pwd)/ros2" ] && continue
        # another checkout's vkd ros2 (its venv active in this shell) is no real ros2cli, as tools/ros2 decides too
        head -c 4096 "$candidate" 2>/dev/null | grep -qF "vkd's stand-in for the ROS 2 CLI" && continue
        real_ros2="$candidate"; break
    done < <(type -ap ros2 2>/dev/null || true)
fi
if [ -n "$real_ros2" ]; then
    echo "vkd: using the real ROS 2 CLI ($real_ros2); not installing the vkd ros2 command"
    rm -f "$venv/bin/ros2"
else
    # The verbs stay in the repository (tools/ros2verbs/): the installed copy is told where they are.
    { echo "#!$(cd "$venv" && pwd)/bin/python"
      tail -n +2 "$root/tools/ros2" | sed "s|^VERBS_HOME = None .*|VERBS_HOME = \"$root/tools\"  # set by install_shim.sh|"
    } > "$venv/bin/ros2"
    grep -q "^VERBS_HOME = \"$root/tools\"" "$venv/bin/ros2" || { echo "vkd: could not set VERBS_HOME in $venv/bin/ros2" >&2; exit 1; }
    chmod +x "$venv/bin/ros2"
    echo "vkd: installed $venv/bin/ros2 (run, param, node, topic, service, lifecycle; verbs from $root/tools/ros2verbs)"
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
