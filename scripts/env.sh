#!/usr/bin/env bash
# Run a command inside the project environment: .venv, the colcon install space, and DDS
# restricted to this host with the shared-memory Fast DDS profile from config/.
#   scripts/env.sh pytest -q test
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck disable=SC1091
source "$root/.venv/bin/activate"
# setup.bash reads unset variables; keep nounset off while sourcing it.
set +u
# shellcheck disable=SC1091
source "$root/install/setup.bash"
# The pip ROS wheels install the core packages (geometry_msgs, ...) into .venv itself: ROS tools
# (ros2 interface, ros2 launch) look packages up on AMENT_PREFIX_PATH, so .venv goes on it too.
case ":${AMENT_PREFIX_PATH:-}:" in
  *":$VIRTUAL_ENV:"*) ;;
  *) export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:+$AMENT_PREFIX_PATH:}$VIRTUAL_ENV" ;;
esac
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$root/config/fastdds_localhost_shm.xml}"
# The nr-reloc command line and reloc_node live in the package's lib directory (what `ros2 run` executes).
export PATH="$root/install/nr_reloc/lib/nr_reloc:$PATH"
export PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}"
exec "$@"
