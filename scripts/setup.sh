#!/usr/bin/env bash
# Set up everything the project needs, idempotently: venv, pinned wheels, CityLearn 1.8.0 data,
# the ROS wheel fix, and a colcon build of every package under src/ into ros2_ws/install.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

if ! ldconfig -p 2>/dev/null | grep -q libgomp.so.1; then
  echo "setup: installing libgomp1 (LightGBM needs it)"
  apt-get update -qq && apt-get install -y -qq libgomp1
fi
missing=()
command -v ip >/dev/null 2>&1 || missing+=(iproute2)      # multi-host tests (network namespaces)
command -v openssl >/dev/null 2>&1 || missing+=(openssl)  # the DDS Security finding's keystore
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  apt-get update -qq && apt-get install -y -qq "${missing[@]}"
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  python3 -m venv .venv
fi
# shellcheck disable=SC1091
source .venv/bin/activate
stamp=.venv/.requirements.sha
want="$(sha256sum requirements.txt | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: installing pinned requirements"
  python -m pip install -q --disable-pip-version-check -r requirements.txt
  # CityLearn only for its data and as a test reference: its own dependency pins are not ours.
  python -m pip install -q --disable-pip-version-check --no-deps citylearn==1.8.0
  python scripts/fix_ros_wheels.py
  echo "$want" > "$stamp"
fi

echo "setup: colcon build"
export AMENT_PREFIX_PATH="$VIRTUAL_ENV"
cd ros2_ws
COLCON_DEFAULTS_FILE="$PWD/colcon_defaults.yaml" colcon --log-base log build > build.log 2>&1 \
  || { tail -50 build.log; echo "setup: colcon build failed (ros2_ws/build.log)"; exit 1; }
cd ..
echo "setup: compiling the ipm solver (numba keeps it on disk)"
# shellcheck disable=SC1091
( source scripts/env.sh && python -c "from ems_optimizer import ipm; ipm.warm()" )
echo "setup: ready (source scripts/env.sh to use the workspace)"
