#!/usr/bin/env bash
# Make one SuperNode authentication key pair per robot (EC P-384, OpenSSH format, ssh-keygen),
# the keys Flower 1.42 expects:
#
#   docker/node-keys.sh [OUT_DIR] [COUNT]     (default: docker/keys next to this script, 7)
#
# Writes OUT_DIR/supernode-<i>      private key: stays on robot i (--auth-supernode-private-key)
#        OUT_DIR/supernode-<i>.pub  public key: registered on the SuperLink by the operator
#                                   (flwr supernode register OUT_DIR/supernode-<i>.pub <connection>)
#
# FORCE=1 overwrites existing keys. Private keys are 0600 (owner only) in a 0700 folder from their
# first byte (the script runs under umask 077; only the public keys are opened up, to 0644);
# KEY_OWNER=user[:group] (chown, so as root) hands them to the user that runs flower-supernode,
# e.g. KEY_OWNER=49999:49999 for the SuperNode container's unprivileged user, which reads the
# bind-mounted key.
set -euo pipefail
umask 077  # this script's own process: every file and folder it makes starts owner-only

out="${1:-$(cd "$(dirname "$0")" && pwd)/keys}"
count="${2:-7}"
command -v ssh-keygen >/dev/null || { echo "node-keys.sh: ssh-keygen not found (openssh-client)" >&2; exit 1; }
mkdir -p "$out"
chmod 700 "$out"
for ((i = 0; i < count; i++)); do
    key="$out/supernode-$i"
    if [ -e "$key" ] && [ "${FORCE:-}" != "1" ]; then
        echo "node-keys.sh: $key exists; set FORCE=1 to replace it" >&2
        exit 1
    fi
    rm -f "$key" "$key.pub"
    ssh-keygen -q -t ecdsa -b 384 -N "" -C "supernode-$i" -f "$key"
    chmod 600 "$key"
    chmod 644 "$key.pub"
    if [ -n "${KEY_OWNER:-}" ]; then
        chown "$KEY_OWNER" "$key"
    fi
done
echo "node-keys.sh: wrote $count key pairs to $out"
