#!/usr/bin/env bash
# docker/e2e.sh on a CI machine that has no Docker engine running: as root, install what it needs
# from Debian's packages (docker.io, docker-compose, mmdebstrap) when missing, start dockerd when
# none answers (host networking only: no bridge, no iptables), run docker/e2e.sh, and stop the
# dockerd this script started (by its PID). Its exit status is e2e.sh's.
#
#   bash docker/e2e-ci.sh          (the line .ci/run runs after the test suite)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"

if [ "$(id -u)" != 0 ]; then
    echo "e2e-ci.sh: needs root (apt-get, dockerd); run docker/e2e.sh directly on a machine with Docker" >&2
    exit 1
fi
missing=()
command -v dockerd >/dev/null || missing+=(docker.io)
{ command -v docker-compose >/dev/null || docker compose version >/dev/null 2>&1; } || missing+=(docker-compose)
command -v mmdebstrap >/dev/null || missing+=(mmdebstrap)
if [ ${#missing[@]} -gt 0 ]; then
    echo "e2e-ci.sh: installing ${missing[*]}"
    apt-get update -q >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${missing[@]}" >/dev/null
fi

dockerd_pid=""
stop_dockerd() {
    if [ -n "$dockerd_pid" ]; then
        kill "$dockerd_pid" 2>/dev/null || true
        for _ in $(seq 30); do kill -0 "$dockerd_pid" 2>/dev/null || break; sleep 1; done
    fi
}
trap stop_dockerd EXIT
if ! docker info >/dev/null 2>&1; then
    log="$(mktemp "${TMPDIR:-/tmp}/mtf-grasp-dockerd.XXXXXX.log")"
    dockerd --iptables=false --ip6tables=false --bridge=none >"$log" 2>&1 &
    dockerd_pid=$!
    for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
    docker info >/dev/null 2>&1 || { echo "e2e-ci.sh: dockerd did not start; see $log" >&2; exit 1; }
fi
bash "$here/e2e.sh"
