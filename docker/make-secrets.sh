#!/bin/sh
# Makes the secrets compose.yaml mounts (under /run/secrets/ in the containers), in
# docker/secrets/ (git-ignored): a gRPC bearer token, a CA, TLS certificates for the recede
# server (names server, localhost, 127.0.0.1) and the Zenoh router (router), Zenoh users with
# random passwords, and the secure Zenoh configs with those passwords filled in.
#
#   sh docker/make-secrets.sh            (from the repository root; needs openssl)
#
# Re-running it keeps what exists; delete docker/secrets/ to start over. The CA key stays in
# docker/secrets/ca.key: keep it elsewhere (or delete it) once the certificates are made.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out="$here/secrets"
mkdir -p "$out"
chmod 700 "$out"
cd "$out"
umask 077

random() { openssl rand -hex 24; }

[ -f recede_token ] || random > recede_token

if [ ! -f recede_ca ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 365 \
    -subj "/CN=recede compose CA" -keyout ca.key -out recede_ca \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign"
fi

leaf() {  # name, subjectAltName
  [ -f "$1_cert" ] && return 0
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$1" \
    -keyout "$1_key" -out "$1.csr"
  printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n' "$2" \
    > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA recede_ca -CAkey ca.key -CAcreateserial -days 365 \
    -out "$1_cert" -extfile "$1.ext"
  rm -f "$1.csr" "$1.ext"
}
leaf recede_server "DNS:server,DNS:localhost,IP:127.0.0.1"
leaf zenoh_router "DNS:router,DNS:localhost,IP:127.0.0.1"

if [ ! -f zenoh_users ]; then
  server_pw=$(random)
  client_pw=$(random)
  printf 'recede-server:%s\nrecede-client:%s\n' "$server_pw" "$client_pw" > zenoh_users
  printf '%s\n' "$client_pw" > zenoh_client_password
  sed "s/CHANGE-ME/$server_pw/" "$here/zenoh/secure/server.json5" > zenoh_server.json5
  sed "s/CHANGE-ME/$client_pw/" "$here/zenoh/secure/client.json5" > zenoh_client.json5
fi
# The containers run as other users (recede: uid 10001; zenohd: root): let them read the files.
chmod 644 recede_token recede_ca ./*_cert ./*_key zenoh_users zenoh_*
echo "secrets in $out"
