#!/usr/bin/env bash
# Make the shared secrets of Flower 1.42's SuperExec authentication (--superexec-auth-secret-file):
# one for the ServerApp's SuperExec and the SuperLink, one per robot for its SuperExec and
# SuperNode. Each side of a link reads the same file; a SuperExec without it is refused.
#
#   docker/superexec-secrets.sh [OUT_DIR] [COUNT]     (default: docker/secrets next to this script, 7)
#
# Writes OUT_DIR/superexec-serverapp  SuperLink + superexec-serverapp
#        OUT_DIR/superexec-<i>        supernode-<i> + superexec-<i>
# 32 random bytes each, hex-encoded without a newline (Flower reads the file's exact bytes).
# Files are 0600 in a 0700 folder from their first byte (umask 077); KEY_OWNER=user[:group]
# (chown, so as root) hands them to the containers' user, e.g. 49999:49999. FORCE=1 replaces
# existing secrets.
set -euo pipefail

out="${1:-$(cd "$(dirname "$0")" && pwd)/secrets}"
count="${2:-7}"
command -v openssl >/dev/null || { echo "superexec-secrets.sh: openssl not found" >&2; exit 1; }
(umask 077 && mkdir -p "$out")
chmod 700 "$out"
names=(superexec-serverapp)
for ((i = 0; i < count; i++)); do names+=("superexec-$i"); done
for name in "${names[@]}"; do
    file="$out/$name"
    if [ -e "$file" ] && [ "${FORCE:-}" != "1" ]; then
        echo "superexec-secrets.sh: $file exists; set FORCE=1 to replace it" >&2
        exit 1
    fi
    rm -f "$file"
    (umask 077 && openssl rand -hex 32 | tr -d '\n' >"$file")
    chmod 600 "$file"
    if [ -n "${KEY_OWNER:-}" ]; then
        chown "$KEY_OWNER" "$file"
    fi
done
echo "superexec-secrets.sh: wrote ${#names[@]} secrets to $out"
