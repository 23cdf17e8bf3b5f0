#!/usr/bin/env bash
# Set up and run the whole test suite (what CI runs).
set -euo pipefail
cd "$(dirname "$0")/.."
# Debian tools some tests use: docker-compose (validates compose.yaml), iproute2 (network namespaces)
need=()
command -v docker-compose >/dev/null 2>&1 || need+=(docker-compose)
command -v ip >/dev/null 2>&1 || need+=(iproute2)
if [ ${#need[@]} -gt 0 ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
scripts/setup.sh test
# on every core (at most 4: the live benches run in real time), a test module to a worker so that
# the benches a module shares start once; -n 0 runs them one after another
exec .venv/bin/python -m pytest -q -n auto --maxprocesses 4 --dist loadscope "$@"
