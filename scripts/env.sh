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
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$root/config/fastdds_localhost_shm.xml}"
# The nr-reloc command line and reloc_node live in the package's lib directory (what `ros2 run` executes).
export PATH="$root/install/nr_reloc/lib/nr_reloc:$PATH"
export PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}"
exec "$@"
