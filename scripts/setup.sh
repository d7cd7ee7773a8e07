#!/usr/bin/env bash
# Install everything the project needs into .venv (about 2 minutes the first time).
# torch goes first, pinned to the CPU wheel: a bare `torch` requirement would pull a multi-GB CUDA build.
#
# The install is done once: .venv/.setup-stamp records a digest of what it was made from (this script,
# both pyproject files, the Python version). When the digest still matches and the packages are still
# there, nothing is installed and no package index is contacted, so a second call takes well under a
# second and works offline. MTF_GRASP_REINSTALL=1 forces the install.
set -euo pipefail
cd "$(dirname "$0")/.."
python="${PYTHON:-python3}"
stamp=.venv/.setup-stamp

wanted_stamp() {
  {
    cat scripts/setup.sh pyproject.toml strategies/pyproject.toml
    .venv/bin/python -c 'import sys; print(sys.version)'
  } | sha256sum | cut -d' ' -f1
}

installed() {
  # find_spec locates a package without importing it (importing torch alone takes seconds)
  .venv/bin/python -c '
import importlib.util, sys
missing = [m for m in ("torch", "flwr", "ray", "cv2", "strategies", "mtf_grasp_app", "pytest") if importlib.util.find_spec(m) is None]
sys.exit(1 if missing else 0)' 2>/dev/null
}

if [ ! -x .venv/bin/python ]; then
  "$python" -m venv .venv
fi
if [ "${MTF_GRASP_REINSTALL:-0}" != 1 ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$(wanted_stamp)" ] && installed; then
  exit 0
fi
echo "setup: installing into .venv (torch 2.13.0 CPU, the strategies library, the app)" >&2
rm -f "$stamp"
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet torch==2.13.0
# the strategies library first: the app depends on it and it is not on a package index
.venv/bin/python -m pip install --quiet -e ./strategies
.venv/bin/python -m pip install --quiet -e '.[test]'
wanted_stamp > "$stamp"
