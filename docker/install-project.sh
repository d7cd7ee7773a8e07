#!/bin/sh
# Install MTF-Grasp into a Flower image (run by the Dockerfiles in this folder).
#
#   install-project.sh SRC_DIR
#
# torch first, from TORCH_INDEX_URL (default: the CPU build); then the strategies library
# (SRC_DIR/strategies, its own distribution, not on any index); then the project from SRC_DIR
# without its simulation-only requirements: the image already holds flwr at the matching version,
# and Ray only serves Flower's simulation engine. Everything is installed at build time: nothing
# is downloaded when a container runs.
#
# An index on plain http (e.g. a wheel folder served on 127.0.0.1 for a build with host
# networking, as docker/e2e.sh does) is trusted for torch only.
set -eu
src="${1:?usage: install-project.sh SRC_DIR}"
torch_version="${TORCH_VERSION:-2.13.0}"
torch_index="${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}"

set -- --index-url "${torch_index}"
case "${torch_index}" in
    http://*) host="${torch_index#http://}"; set -- "$@" --trusted-host "${host%%[:/]*}" ;;
esac
# torch alone from its index, then its own requirements (filelock, sympy, ...) from the default
# index: a wheel folder or mirror may hold torch only, and torch is never taken from elsewhere
python -m pip install --no-cache-dir --no-deps "torch==${torch_version}" "$@"
python -m pip install --no-cache-dir "torch==${torch_version}"

python -m pip install --no-cache-dir "$src/strategies"

sed -i -e '/"flwr\[simulation\]/d' -e '/"ray>=/d' "$src/pyproject.toml"
if grep -q -e 'flwr\[simulation\]' -e '"ray>=' "$src/pyproject.toml"; then
    echo "install-project.sh: could not drop flwr[simulation]/ray from $src/pyproject.toml" >&2
    exit 1
fi
python -m pip install --no-cache-dir "$src"

# fail the build, not the first round, when something is missing
python -c "import flwr, torch, mtf_grasp_app.client_app, mtf_grasp_app.server_app; \
print('flwr', flwr.__version__, 'torch', torch.__version__, 'cuda', torch.cuda.is_available())"
rm -rf "$src"
