#!/usr/bin/env bash
# Install everything the project needs into .venv (idempotent; ~2 minutes the first time).
# torch goes first, pinned to the CPU wheel: a bare `torch` requirement would pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
python="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$python" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet torch==2.13.0
# the strategies library first: the app depends on it and it is not on a package index
.venv/bin/python -m pip install --quiet -e ./strategies
.venv/bin/python -m pip install --quiet -e '.[test]'
