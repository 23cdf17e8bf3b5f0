#!/usr/bin/env bash
# Set up and run the main job: the paper's step protocol at 1200 r/min, report in runs/paper-steps-1200.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/valvebench run "${1:-paper-steps-1200}" --out "runs/${1:-paper-steps-1200}" "${@:2}"
