#!/bin/sh
# Throwaway development PKI for deploy/compose.yaml (never for production: see SECURITY.md).
#   deploy/make-dev-certs.sh deploy/secrets
# Writes ca.crt/ca.key, sidecar.crt/.key (server + client auth; names sidecar, localhost,
# 127.0.0.1), robot.crt/.key (client auth), a random auth-token and state.key (the episode-state key),
# and for the help desk desk.crt/.key (names desk, localhost, 127.0.0.1), desk-robot-token (what robots
# send it) and desk-operators (`operator:<token>`, the page's login), all mode 0600.
set -eu
out=${1:-deploy/secrets}
mkdir -p "$out"
umask 077
cd "$out"
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 30 \
  -subj "/CN=insight-dev-ca" -keyout ca.key -out ca.crt
issue() {  # name, CN, extendedKeyUsage, subjectAltName
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$2" -keyout "$1.key" -out "$1.csr"
  printf 'extendedKeyUsage=%s\nsubjectAltName=%s\n' "$3" "$4" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.crt -CAkey ca.key -CAcreateserial -days 30 -extfile "$1.ext" -out "$1.crt"
  rm "$1.csr" "$1.ext"
}
issue sidecar insight-sidecar serverAuth,clientAuth "DNS:sidecar,DNS:insight-sidecar,DNS:localhost,IP:127.0.0.1"
issue robot robot-1 clientAuth "DNS:robot-1"
issue desk insight-desk serverAuth "DNS:desk,DNS:insight-desk,DNS:localhost,IP:127.0.0.1"
openssl rand -hex 32 > auth-token
openssl rand 32 > state.key  # signs episode states (--state-key-file); one per fleet
openssl rand -hex 32 > desk-robot-token
printf 'operator:%s\n' "$(openssl rand -hex 32)" > desk-operators
echo "wrote $(pwd): ca.crt sidecar.crt/.key robot.crt/.key auth-token state.key desk.crt/.key desk-robot-token desk-operators"
