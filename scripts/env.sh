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
export PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}"
exec "$@"
