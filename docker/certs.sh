#!/usr/bin/env bash
# Make the TLS files of a Flower 1.42 SuperLink with openssl: a private CA and a server
# certificate signed by it.
#
#   docker/certs.sh [OUT_DIR]          (default: docker/certs next to this script)
#
# Writes OUT_DIR/ca.crt      CA certificate: give it to every SuperNode (--root-certificates),
#                            SuperExec and `flwr` user (root-certificates in the connection)
#        OUT_DIR/ca.key      CA private key: keep it off the fleet (it is never mounted)
#        OUT_DIR/server.pem  SuperLink certificate (--ssl-certfile)
#        OUT_DIR/server.key  SuperLink private key (--ssl-keyfile)
#
# Environment:
#   SUPERLINK_SAN  subjectAltName of the SuperLink certificate: every name and address robots
#                  and users reach it by (default "DNS:superlink,DNS:localhost,IP:127.0.0.1";
#                  add e.g. ",DNS:superlink.lab.example,IP:10.0.0.5" for real machines)
#   CERT_DAYS      validity in days (default 365)
#   KEY_ALG        ec (default: ECDSA P-384 keys, made in milliseconds) or rsa
#   KEY_BITS       RSA key size with KEY_ALG=rsa (default 4096)
#   FORCE=1        overwrite existing files (otherwise the script refuses)
#   KEY_OWNER      user[:group] to hand server.key to (chown, so as root), e.g. 49999:49999, the
#                  unprivileged user of the SuperLink image, which reads the bind-mounted key
#
# Both private keys are 0600 (owner only) in a 0700 folder from their first byte (this script runs
# under umask 077; only the two certificates are opened up, to 0644); ca.key is never mounted anywhere.
set -euo pipefail
umask 077  # this script's own process: every file and folder it makes starts owner-only

out="${1:-$(cd "$(dirname "$0")" && pwd)/certs}"
san="${SUPERLINK_SAN:-DNS:superlink,DNS:localhost,IP:127.0.0.1}"
days="${CERT_DAYS:-365}"
case "${KEY_ALG:-ec}" in
    ec)  newkey=(-newkey ec -pkeyopt ec_paramgen_curve:secp384r1); usage="digitalSignature" ;;
    rsa) newkey=(-newkey "rsa:${KEY_BITS:-4096}"); usage="digitalSignature,keyEncipherment" ;;
    *)   echo "certs.sh: KEY_ALG must be ec or rsa, got ${KEY_ALG}" >&2; exit 1 ;;
esac

command -v openssl >/dev/null || { echo "certs.sh: openssl not found" >&2; exit 1; }
if [ -e "$out/ca.key" ] && [ "${FORCE:-}" != "1" ]; then
    echo "certs.sh: $out/ca.key exists; set FORCE=1 to make new certificates" >&2
    exit 1
fi
mkdir -p "$out"
chmod 700 "$out"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

openssl req -x509 "${newkey[@]}" -sha384 -days "$days" -nodes \
    -keyout "$out/ca.key" -out "$out/ca.crt" -subj "/CN=MTF-Grasp federation CA" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null

openssl req "${newkey[@]}" -sha384 -nodes \
    -keyout "$out/server.key" -out "$work/server.csr" -subj "/CN=superlink" 2>/dev/null

cat >"$work/server.ext" <<EOF
subjectAltName = $san
basicConstraints = critical,CA:FALSE
keyUsage = critical,$usage
extendedKeyUsage = serverAuth
EOF

openssl x509 -req -sha384 -days "$days" -in "$work/server.csr" \
    -CA "$out/ca.crt" -CAkey "$out/ca.key" -CAcreateserial -CAserial "$work/ca.srl" \
    -extfile "$work/server.ext" -out "$out/server.pem" 2>/dev/null

openssl verify -CAfile "$out/ca.crt" "$out/server.pem" >/dev/null
chmod 600 "$out/ca.key" "$out/server.key"
chmod 644 "$out/ca.crt" "$out/server.pem"
if [ -n "${KEY_OWNER:-}" ]; then
    chown "$KEY_OWNER" "$out/server.key"
fi
echo "certs.sh: wrote $out/{ca.crt,ca.key,server.pem,server.key} (SAN $san)"
