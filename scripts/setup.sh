#!/usr/bin/env bash
# Create .venv and install valvebench into it (with the test extras when asked), then compile
# the numeric kernels into numba's cache so that the first run is as fast as the next.
# Done already for this pyproject.toml (and these extras): returns at once.
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
# what an install is for: the project's dependencies and extras, and the Python running them
want="$( (cat pyproject.toml; .venv/bin/python -V) | sha256sum | cut -d' ' -f1)"
stamp=".venv/.valvebench-setup${extras:+-$extras}"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
.venv/bin/python -m pip install --quiet --upgrade pip
if [ -n "$extras" ]; then
  .venv/bin/python -m pip install --quiet -e ".[$extras]"
else
  .venv/bin/python -m pip install --quiet -e .
fi
.venv/bin/python -c "from valvebench.runner import warm_up; warm_up()"
echo "$want" > "$stamp"
if [ -n "$extras" ]; then
  echo "$want" > .venv/.valvebench-setup  # the extras install the base too
fi
