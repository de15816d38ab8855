#!/bin/sh
# A throw-away CA and one certificate for every priormap service, for trying TLS out; production uses its
# own CA (cert-manager, a corporate PKI). Writes ca.crt, tls.crt and tls.key into DIR; never commit them.
#
#   deploy/components/tls/make-dev-certs.sh DIR [extra DNS names...]
set -eu
dir=${1:?usage: make-dev-certs.sh DIR [extra DNS names...]}
shift
mkdir -p "$dir"
cd "$dir"
names="DNS:localhost,IP:127.0.0.1,DNS:maptile,DNS:perception,DNS:mapbuilder,DNS:zenoh,DNS:zenoh-router"
for extra in "$@"; do names="$names,DNS:$extra"; done
openssl req -x509 -newkey rsa:3072 -nodes -days 30 -subj "/CN=priormap dev CA" \
    -keyout ca.key -out ca.crt 2>/dev/null
openssl req -newkey rsa:3072 -nodes -subj "/CN=priormap" -keyout tls.key -out tls.csr 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n' \
    "$names" > tls.ext
openssl x509 -req -in tls.csr -CA ca.crt -CAkey ca.key -CAcreateserial -days 30 -extfile tls.ext \
    -out tls.crt 2>/dev/null
rm -f tls.csr tls.ext ca.srl
chmod 0644 ca.crt tls.crt tls.key  # the services run as uid 10001 and read them through a read-only mount
echo "wrote $dir/ca.crt, $dir/tls.crt and $dir/tls.key (SANs: $names)"
