#!/usr/bin/env bash
# Set up everything nr_reloc needs, skipping what is already done:
#   1. the system library open3d needs (libusb-1.0), via apt-get when run as root;
#   2. .venv with the pinned requirements (re-installed only when requirements*.txt change);
#   3. colcon build of nr_reloc_msgs and nr_reloc into build/ and install/ (re-run only when
#      package sources changed).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
PY="${PYTHON:-python3}"

if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0"; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[bootstrap] installing libusb-1.0-0 (needed by open3d)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "[bootstrap] open3d needs libusb-1.0: run 'sudo apt-get install libusb-1.0-0'" >&2
    exit 1
  fi
fi

req_hash="$(cat requirements.txt requirements-ros.txt | sha256sum | cut -c1-16)"
if [ ! -x .venv/bin/python ] || [ "$(cat .venv/.requirements-hash 2>/dev/null)" != "$req_hash" ]; then
  echo "[bootstrap] creating .venv with pinned requirements (first run takes a few minutes)"
  [ -x .venv/bin/python ] || "$PY" -m venv .venv
  .venv/bin/pip install -q --disable-pip-version-check -r requirements.txt -r requirements-ros.txt > .venv/pip-install.log 2>&1 \
    || { tail -40 .venv/pip-install.log >&2; echo "[bootstrap] pip install failed (full log: .venv/pip-install.log)" >&2; exit 1; }
  echo "$req_hash" > .venv/.requirements-hash
fi

# colcon: rebuild when any package file is newer than the last build stamp.
stamp=install/.nr_reloc_build_stamp
if [ ! -f "$stamp" ] || [ -n "$(find nr_reloc_msgs package.xml setup.py setup.cfg config resource -newer "$stamp" -print -quit)" ]; then
  echo "[bootstrap] colcon build (nr_reloc_msgs, nr_reloc)"
  (
    # shellcheck disable=SC1091
    source .venv/bin/activate
    export AMENT_PREFIX_PATH="$VIRTUAL_ENV" CMAKE_PREFIX_PATH="$VIRTUAL_ENV"
    colcon --log-base log build --symlink-install --base-paths . nr_reloc_msgs \
      --event-handlers console_cohesion- summary- > build.log 2>&1 || { cat build.log >&2; exit 1; }
  )
  touch "$stamp"
fi
