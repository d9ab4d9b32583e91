#!/usr/bin/env bash
# Set up (idempotent), then run the whole test suite.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
# shellcheck disable=SC1091
source "$ROOT/scripts/env.sh"
cd "$ROOT"
export EMS_MODEL_DIR="${EMS_MODEL_DIR:-$ROOT/.venv/ems-models}"
exec python -m pytest "$@"
