#!/usr/bin/env bash
# The strategies library stands alone: in a fresh virtual environment, `pip install ./strategies`
# (flwr and numpy, no torch), then `from strategies import MTFGrasp, FedNova` and tests/strategies
# must pass without importing torch or mtf_grasp_app. CI calls this; it leaves nothing behind.
set -euo pipefail
cd "$(dirname "$0")/.."
repo="$(pwd)"
python="${PYTHON:-python3}"
work="$(mktemp -d "${TMPDIR:-/tmp}/strategies-alone.XXXXXX")"
trap 'rm -rf "$work"' EXIT
started=$SECONDS

# Install from a copy: pip builds in the source folder, and the repository stays as it was.
mkdir "$work/src"
cp -r strategies "$work/src/strategies"
rm -rf "$work/src/strategies/build" "$work/src/strategies"/*.egg-info
"$python" -m venv "$work/venv"
venv="$work/venv/bin"
"$venv/python" -m pip install --quiet "$work/src/strategies" 'pytest>=8'
if "$venv/python" -m pip show torch >/dev/null 2>&1; then
  echo "check-strategies-alone: torch got installed with ./strategies" >&2
  exit 1
fi

# The import, from outside the repository (and -P: not from the working folder), so that the
# installed package is the one found.
(cd "$work" && "$venv/python" -P -c "
import sys
from strategies import FedNova, MTFGrasp
import strategies
assert 'site-packages' in strategies.__file__, strategies.__file__
heavy = sorted(m for m in ('torch', 'mtf_grasp_app', 'ray') if m in sys.modules)
assert not heavy, f'importing strategies loaded {heavy}'
print('installed', strategies.__file__, '->', MTFGrasp.__name__, FedNova.__name__)
")

# The tests, against the installed package: -P keeps the working folder off sys.path and
# --import-mode=append puts the repository after site-packages, so `strategies` resolves to the
# installed copy while `tests.strategies.toy_app` still resolves to the repository's file.
"$venv/python" -P -c "
import sys
import pytest
code = pytest.main(['-q', '-p', 'no:cacheprovider', '--import-mode=append', 'tests/strategies'])
import strategies
assert 'site-packages' in strategies.__file__, f'tests ran against {strategies.__file__}'
heavy = sorted(m for m in ('torch', 'mtf_grasp_app') if m in sys.modules)
assert not heavy, f'tests/strategies imported {heavy}'
sys.exit(code)
"
echo "check-strategies-alone: passed in $((SECONDS - started)) s"
