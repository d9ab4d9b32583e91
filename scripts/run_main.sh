#!/usr/bin/env bash
# The main job: set up (idempotent), then the full-year phase-3 closed loop through the ROS 2 graph.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
# shellcheck disable=SC1091
source "$ROOT/scripts/env.sh"
cd "$ROOT"
exec ems run --mode graph --out "${EMS_OUT:-runs/main}" "$@"
