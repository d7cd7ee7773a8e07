#!/usr/bin/env bash
# Set up, then run the tests.
#
#   bash scripts/test.sh          the fast tests: everything not marked slow (a few minutes on 2 cores)
#   bash scripts/test.sh --all    every test, real Flower simulations and loopback deployments included (CI)
#
# Other arguments go to pytest, e.g. `bash scripts/test.sh tests/grasp -x`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export FLWR_TELEMETRY_ENABLED=0 FLWR_DISABLE_UPDATE_CHECK=1
select=(-m "not slow")
args=()
for arg in "$@"; do
  if [ "$arg" = --all ]; then select=(); else args+=("$arg"); fi
done
exec .venv/bin/python -m pytest "${select[@]}" "${args[@]}"
