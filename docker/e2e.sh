#!/usr/bin/env bash
# The Docker stack end to end: build the images, bring up docker/compose.yml (1 SuperLink, the
# ServerApp's SuperExec, 7 robots = SuperNode + SuperExec) with TLS, SuperNode authentication and
# SuperExec authentication, run the quick profile (conf/quick.toml) with `flwr run`, check that
# the run finished `completed` and that every robot's container holds the delivered final model
# (the server's model bit for bit, and `mtf-grasp predict` runs from it), then tear everything
# down and remove what this script created.
#
#   bash docker/e2e.sh                 (as root, or as a user of the docker group; see KEY_OWNER)
#
# Everything uses the host's network and 127.0.0.1: the script checks that every TCP listener of
# its containers is on the loopback address, and the run's data is made here (synthetic sets),
# so no container downloads anything at run time.
#
# Base images: Flower's official flwr/* images with USE_OFFICIAL_IMAGES=1; otherwise (the
# default: Docker Hub is not always reachable) a Debian bookworm root file system made with
# mmdebstrap, imported with `docker import`, plus docker/e2e-base.Dockerfile (Debian's Python,
# flwr 1.42.0 from PyPI, user app uid 49999). torch comes from TORCH_WHEEL_DIR when it holds the
# CPU wheel (default /opt/wheels; served on 127.0.0.1 for the build) or else from TORCH_INDEX_URL.
#
# Environment:
#   USE_OFFICIAL_IMAGES=1   build on flwr/superexec, flwr/superlink, flwr/supernode (pulls them)
#   KEEP_IMAGES=1           keep the images this run built (a rerun then skips the builds)
#   KEEP_WORK=1             keep the work folder (certificates, keys, data, logs)
#   RUN_TIMEOUT             seconds for `flwr run` (default 1800)
#   PYTHON                  the interpreter with this project and flwr (default .venv/bin/python)
# Exit status 0 only when every check passed; the last line gives the wall time.
set -euo pipefail

started=$(date +%s)
repo="$(cd "$(dirname "$0")/.." && pwd)"
python="${PYTHON:-$repo/.venv/bin/python}"
bin="$(dirname "$python")"
flwr="$bin/flwr"
mtf_grasp="$bin/mtf-grasp"
num_robots=7
run_name="e2e"
project="mtf-grasp-e2e"
tag="e2e"
debian_image="mtf-grasp-e2e-debian:bookworm"
base_image="mtf-grasp-e2e-base:1.42.0"
robot_ports=(9094 9095 9096 9097 9098 9099 9100)   # as in docker/compose.yml

say() { printf '[e2e %4ss] %s\n' "$(($(date +%s) - started))" "$*"; }
fail() { say "FAILED: $*"; exit 1; }

for tool in docker openssl ssh-keygen; do
    command -v "$tool" >/dev/null || fail "$tool not found"
done
[ -x "$flwr" ] && [ -x "$mtf_grasp" ] || fail "flwr / mtf-grasp not found next to $python (bash scripts/setup.sh)"
if docker compose version >/dev/null 2>&1; then
    compose_bin=(docker compose)
else
    command -v docker-compose >/dev/null || fail "neither 'docker compose' nor docker-compose found"
    compose_bin=(docker-compose)
fi
docker info >/dev/null 2>&1 || fail "no Docker engine answers (start dockerd)"

work="$(mktemp -d "${TMPDIR:-/tmp}/mtf-grasp-e2e.XXXXXX")"
created_images=()
wheel_server=""

compose() { "${compose_bin[@]}" -p "$project" -f "$repo/docker/compose.yml" "$@"; }

cleanup() {
    local status=$?
    set +e
    say "tearing down"
    if [ -n "${compose_ready:-}" ]; then
        compose logs --no-color >"$work/compose.log" 2>&1
        compose down --volumes --remove-orphans >"$work/down.log" 2>&1
    fi
    [ -n "$wheel_server" ] && kill "$wheel_server" 2>/dev/null
    if [ "${KEEP_IMAGES:-}" != "1" ] && [ ${#created_images[@]} -gt 0 ]; then
        docker rmi "${created_images[@]}" >/dev/null 2>&1   # with their untagged build layers
    fi
    left="$(docker ps -a --filter "label=com.docker.compose.project=$project" -q)"
    [ -z "$left" ] || say "WARNING: containers left: $left"
    if [ "${KEEP_WORK:-}" = "1" ] || [ $status -ne 0 ]; then
        say "work folder kept: $work (compose.log holds every container's log)"
    else
        rm -rf "$work"
    fi
    say "wall time $(($(date +%s) - started)) s, exit status $status"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

free_port() { "$python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
port_free() { "$python" -c 'import socket, sys; s = socket.socket(); s.bind(("127.0.0.1", int(sys.argv[1])))' "$1" 2>/dev/null; }
have_image() { docker image inspect "$1" >/dev/null 2>&1; }

for port in "${robot_ports[@]}"; do
    port_free "$port" || fail "port $port (a robot's Runtime API in docker/compose.yml) is in use"
done
export SUPERLINK_PORT="$(free_port)" SUPERLINK_HOST=127.0.0.1 MTF_GRASP_VERSION="$tag"
# a one-off trial keeps the SuperLink's state in memory: its SQLite file answers "database is
# locked" on a saturated machine, and nothing here outlives the run
export SUPERLINK_DATABASE=":flwr-in-memory:"
export CERTS_DIR="$work/certs" KEYS_DIR="$work/keys" SECRETS_DIR="$work/secrets"
export ROBOT_DATA="$work/robot-data" SERVER_DATA="$work/server-data"
export FLWR_HOME="$work/flwr-home" FLWR_TELEMETRY_ENABLED=0 FLWR_DISABLE_UPDATE_CHECK=1

# ------------------------------------------------------------------ base images
if [ "${USE_OFFICIAL_IMAGES:-}" = "1" ]; then
    unset SUPERLINK_BASE_IMAGE SUPEREXEC_BASE_IMAGE SUPERNODE_IMAGE
else
    if ! have_image "$debian_image"; then
        command -v mmdebstrap >/dev/null || fail "mmdebstrap not found (apt-get install mmdebstrap)"
        say "making a Debian bookworm root file system (mmdebstrap)"
        mmdebstrap --quiet --variant=minbase --include=python3,python3-venv,ca-certificates bookworm \
            "$work/rootfs.tar" >"$work/mmdebstrap.log" 2>&1 || fail "mmdebstrap (see $work/mmdebstrap.log)"
        docker import "$work/rootfs.tar" "$debian_image" >/dev/null
        rm -f "$work/rootfs.tar"
        created_images+=("$debian_image")
    fi
    if ! have_image "$base_image"; then
        say "building $base_image (docker/e2e-base.Dockerfile)"
        mkdir -p "$work/base-context"
        cp "$repo/docker/e2e-base.Dockerfile" "$work/base-context/Dockerfile"
        bundle="$("$python" -m pip config get global.cert 2>/dev/null || true)"
        [ -f "$bundle" ] || bundle=/etc/ssl/certs/ca-certificates.crt
        cp "$bundle" "$work/base-context/build-ca-bundle.crt"
        DOCKER_BUILDKIT=0 docker build --force-rm --network host --build-arg "DEBIAN_IMAGE=$debian_image" \
            -t "$base_image" "$work/base-context" >"$work/base-build.log" 2>&1 \
            || fail "base image build (see $work/base-build.log)"
        created_images+=("$base_image")
    fi
    export SUPERLINK_BASE_IMAGE="$base_image" SUPEREXEC_BASE_IMAGE="$base_image" SUPERNODE_IMAGE="$base_image"
fi

# ------------------------------------------------------------------ project images
wheel_dir="${TORCH_WHEEL_DIR:-/opt/wheels}"
wheel="$(ls "$wheel_dir"/torch-2.13.0+cpu-*.whl 2>/dev/null | head -n 1 || true)"
if [ -n "$wheel" ] && [ -z "${TORCH_INDEX_URL:-}" ]; then
    mkdir -p "$work/wheels/simple/torch"
    ln -s "$wheel" "$work/wheels/simple/torch/"
    wheel_port="$(free_port)"
    "$python" -m http.server "$wheel_port" --bind 127.0.0.1 --directory "$work/wheels" >"$work/wheels.log" 2>&1 &
    wheel_server=$!
    export TORCH_INDEX_URL="http://127.0.0.1:$wheel_port/simple"
fi
to_build=()
for image in superlink superexec; do
    have_image "mtf-grasp-$image:$tag" || { to_build+=("$image"); created_images+=("mtf-grasp-$image:$tag"); }
done
if [ ${#to_build[@]} -gt 0 ]; then
    say "building mtf-grasp-{${to_build[*]}}:$tag (torch from ${TORCH_INDEX_URL:-the CPU index})"
    build_started=$(date +%s)
    services=()
    for image in "${to_build[@]}"; do
        [ "$image" = superlink ] && services+=(superlink) || services+=(superexec-serverapp)
    done
    build_flags=()
    [ "${compose_bin[0]}" = docker-compose ] && build_flags=(--force-rm)   # no containers left by a failed step
    compose build "${build_flags[@]}" "${services[@]}" >"$work/build.log" 2>&1 || fail "image build (see $work/build.log)"
    say "images built in $(($(date +%s) - build_started)) s"
fi
[ -n "$wheel_server" ] && { kill "$wheel_server"; wheel_server=""; }

# ------------------------------------------------------------------ secrets and data
owner=()
[ "$(id -u)" = 0 ] && owner=(env KEY_OWNER=49999:49999)   # the images' user reads the 0600 files
"${owner[@]}" bash "$repo/docker/certs.sh" "$CERTS_DIR" >/dev/null
"${owner[@]}" bash "$repo/docker/node-keys.sh" "$KEYS_DIR" "$num_robots" >/dev/null
"${owner[@]}" bash "$repo/docker/superexec-secrets.sh" "$SECRETS_DIR" "$num_robots" >/dev/null
for ((i = 0; i < num_robots; i++)); do
    "$mtf_grasp" synth --out "$ROBOT_DATA/robot-$i" --seed "$((10 + i))" --scale 0.05 --quiet >/dev/null
done
"$mtf_grasp" synth --out "$SERVER_DATA" --seed 99 --scale 0.05 --quiet >/dev/null
mkdir -p "$FLWR_HOME"
cat >"$FLWR_HOME/config.toml" <<EOF
[superlink]
default = "e2e"

[superlink.e2e]
address = "127.0.0.1:$SUPERLINK_PORT"
root-certificates = "$CERTS_DIR/ca.crt"
EOF

# ------------------------------------------------------------------ bring the stack up
compose_ready=1
say "starting the SuperLink (127.0.0.1:$SUPERLINK_PORT, TLS) and the ServerApp's SuperExec"
up_started=$(date +%s)
compose up -d --no-build superlink superexec-serverapp >"$work/up.log" 2>&1 || fail "compose up (see $work/up.log)"
listening() { "$python" -c 'import socket, sys; socket.create_connection(("127.0.0.1", int(sys.argv[1])), 2).close()' "$1" 2>/dev/null; }
deadline=$(($(date +%s) + 120))
until listening "$SUPERLINK_PORT"; do
    [ "$(date +%s)" -lt "$deadline" ] || fail "the SuperLink did not open 127.0.0.1:$SUPERLINK_PORT within 120 s"
    sleep 2
done
for ((i = 0; i < num_robots; i++)); do
    tries=0
    # the first call may come while the SuperLink's HTTP API is still starting: a few retries
    until "$flwr" supernode register "$KEYS_DIR/supernode-$i.pub" e2e >>"$work/register.log" 2>&1; do
        tries=$((tries + 1))
        [ "$tries" -lt 15 ] || fail "flwr supernode register (see $work/register.log)"
        sleep 2
    done
done
say "7 robot keys registered; starting the robots"
compose up -d --no-build >>"$work/up.log" 2>&1 || fail "compose up (see $work/up.log)"
online() {
    "$flwr" supernode list e2e --format json 2>/dev/null | "$python" -c \
        'import json, sys; print(sum(1 for n in json.load(sys.stdin).get("nodes", []) if str(n.get("status", "online")).lower() == "online"))' \
        2>/dev/null || echo 0
}
deadline=$(($(date +%s) + 300))
until [ "$(online)" -ge "$num_robots" ]; do
    [ "$(date +%s)" -lt "$deadline" ] || fail "only $(online) of $num_robots SuperNodes online after 300 s"
    sleep 3
done
say "all $num_robots SuperNodes online (stack up in $(($(date +%s) - up_started)) s)"

# every TCP listener of the stack's processes is on 127.0.0.1
containers="$(compose ps -q)"
"$python" - "$containers" <<'EOF' || fail "a container listens on a non-loopback address"
import os, subprocess, sys
ids = sys.argv[1].split()
roots = {int(subprocess.check_output(["docker", "inspect", "-f", "{{.State.Pid}}", c], text=True)) for c in ids}
children: dict[int, list[int]] = {}
for entry in os.listdir("/proc"):
    if entry.isdigit():
        try:
            ppid = int(open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()[1])
        except OSError:
            continue
        children.setdefault(ppid, []).append(int(entry))
pids, todo = set(), list(roots)
while todo:
    pid = todo.pop()
    if pid not in pids:
        pids.add(pid)
        todo += children.get(pid, [])
inodes = set()
for pid in pids:
    try:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    except OSError:
        continue
listeners = []
for table, loopback in (("/proc/net/tcp", "0100007F"), ("/proc/net/tcp6", "00000000000000000000000001000000")):
    for line in open(table).read().splitlines()[1:]:
        fields = line.split()
        if fields[3] == "0A" and fields[9] in inodes:  # LISTEN
            address, port = fields[1].split(":")
            listeners.append((address == loopback, address, int(port, 16)))
print("listeners:", sorted((port, "loopback" if ok else address) for ok, address, port in listeners))
sys.exit(0 if listeners and all(ok for ok, _, _ in listeners) else 1)
EOF

# ------------------------------------------------------------------ the run
{
    cat "$repo/conf/quick.toml"
    printf '%s\n' 'data-dir = "/data"' 'output-dir = "/results"' "run-name = \"$run_name\"" \
        "min-robots = $num_robots" 'node-timeout = 300.0' 'phase-timeout = 600.0'
} >"$work/run.toml"
say "flwr run (quick profile)"
run_started=$(date +%s)
timeout "${RUN_TIMEOUT:-1800}" "$flwr" run "$repo" e2e --stream --run-config "$work/run.toml" >"$work/flwr-run.log" 2>&1 \
    || say "flwr run exited $? (its status is read below)"
run_id="$(sed -n 's/.*Successfully started run \([0-9]*\).*/\1/p' "$work/flwr-run.log" | head -n 1)"
[ -n "$run_id" ] || fail "flwr run started no run (see $work/flwr-run.log)"
status=""
for _ in $(seq 60); do
    status="$("$flwr" ls e2e --run-id "$run_id" --format json 2>/dev/null \
        | "$python" -c 'import json, sys; print(json.load(sys.stdin)["runs"][0]["status"])' 2>/dev/null || true)"
    case "$status" in finished:*) break ;; esac
    sleep 2
done
say "run $run_id: $status after $(($(date +%s) - run_started)) s"
[ "$status" = "finished:completed" ] || fail "run $run_id ended '$status' (see $work/flwr-run.log)"

# ------------------------------------------------------------------ the final model on every robot
digest='import sys; from mtf_grasp_app.federation.delivery import state_dict_digest; from mtf_grasp_app.grasp.checkpoint import load_model; print(state_dict_digest(load_model(sys.argv[1])[0].state_dict()))'
compose exec -T superexec-serverapp cat "/results/$run_name/results.json" >"$work/results.json"
server_digest="$(compose exec -T superexec-serverapp python -c "$digest" "/results/$run_name/model.pt" | tail -n 1)"
"$python" - "$work/results.json" "$num_robots" "$run_name" <<'EOF' || fail "results.json (see $work/results.json)"
import json, sys
results = json.load(open(sys.argv[1]))
num_robots, run_name = int(sys.argv[2]), sys.argv[3]
final = results["final"]
expected = {str(i): f"/models/{run_name}/model.pt" for i in range(num_robots)}
print(f"results.json: status {results['status']}, {len(results['rounds'])} rounds, accuracy {final['accuracy']:.4f}, "
      f"delivered to {sorted(final['delivered'])}, failures {final['delivery-failures']}")
assert results["status"] == "completed", results["status"]
assert final["delivered"] == expected and final["delivery-failures"] == {}, final
EOF
for ((i = 0; i < num_robots; i++)); do
    robot_digest="$(compose exec -T "superexec-$i" python -c "$digest" "/models/$run_name/model.pt" | tail -n 1)"
    [ "$robot_digest" = "$server_digest" ] || fail "robot $i holds ${robot_digest:0:12}…, the server's model is ${server_digest:0:12}…"
done
say "all $num_robots robots hold the server's final model (digest ${server_digest:0:12}…)"
compose exec -T superexec-3 sh -c "cd /data/01 && mtf-grasp predict --checkpoint /models/$run_name/model.pt \
    --rgb pcd0100r.png --depth pcd0100d.tiff --annotations pcd0100cpos.txt --out /tmp/predict.png" \
    >"$work/predict.log" 2>&1 || fail "mtf-grasp predict on robot 3 (see $work/predict.log)"
say "robot 3: $(grep -m 1 'model input' "$work/predict.log")"
say "PASSED"
