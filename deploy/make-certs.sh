#!/usr/bin/env bash
# Make a private CA and the certificates of the robot router and the farm client for Zenoh mTLS.
#
#   deploy/make-certs.sh OUT_DIR [ROUTER_HOST ...]
#
# OUT_DIR gets ca.pem/ca.key (kept if already there), router.pem/router.key and farm.pem/farm.key (EC P-256, PEM; keys in
# PKCS#8, which rustls reads). The router certificate names every ROUTER_HOST (DNS names or IP
# addresses) in its subjectAltName, because the farm checks the name it connects to against it;
# localhost and 127.0.0.1 are always included. Common names: "cabbage-router" and "cabbage-farm"
# (override with ROUTER_CN / FARM_CN): the router's access control grants rights by the farm's CN.
# Nothing here is secret except the *.key files: keep them out of git (deploy/.gitignore does).
set -euo pipefail

out=${1:?usage: make-certs.sh OUT_DIR [ROUTER_HOST ...]}
shift
ROUTER_CN=${ROUTER_CN:-cabbage-router}
FARM_CN=${FARM_CN:-cabbage-farm}
DAYS=${DAYS:-825}
mkdir -p "$out"
umask 077

san="DNS:localhost,IP:127.0.0.1"
for h in "$@"; do
  if [[ $h =~ ^[0-9.]+$ || $h == *:* ]]; then san="$san,IP:$h"; else san="$san,DNS:$h"; fi
done

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# The CA: self-signed, allowed to sign certificates and nothing else. An existing one in OUT_DIR is
# kept, so more robots and farms can be added under the same CA.
if [[ -f $out/ca.pem && -f $out/ca.key ]]; then
  echo "reusing the CA in $out"
elif [[ -f $out/ca.pem ]]; then
  # A new CA here would overwrite ca.pem, and every robot and farm holding certificates of the old
  # one would stop trusting the new ones: refuse, and say how to go on.
  echo "make-certs: $out/ca.pem exists but $out/ca.key does not: copy the CA's key back from where it" >&2
  echo "is kept offline to add certificates under the same CA, or remove $out/ca.pem to start a new CA" >&2
  echo "(every robot and farm then needs the new ca.pem and new certificates)" >&2
  exit 2
elif [[ -f $out/ca.key ]]; then
  # a CA key without its certificate: overwriting it would lose the key the CA signs with
  echo "make-certs: $out/ca.key exists but $out/ca.pem does not: copy the CA's certificate back beside it," >&2
  echo "or move ca.key away to start a new CA" >&2
  exit 2
else
  key "$out/ca.key"
  openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$DAYS" -subj "/O=cabbage/CN=cabbage-ca" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem"
fi

# leaf NAME CN EXT: a key, a CSR and a CA-signed certificate with the given extensions.
leaf() {
  local name=$1 cn=$2 ext=$3
  key "$out/$name.key"
  openssl req -new -key "$out/$name.key" -subj "/O=cabbage/CN=$cn" -out "$out/$name.csr"
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -sha256 -days "$DAYS" -extfile <(printf '%s\n' "$ext") -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr"
}

# The router serves TLS to the farm and, as a client of other routers, may also present it.
leaf router "$ROUTER_CN" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san"
# The farm only ever connects: a client certificate.
leaf farm "$FARM_CN" "basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
subjectAltName=DNS:$FARM_CN"

rm -f "$out/ca.srl"
chmod 644 "$out"/*.pem
openssl verify -CAfile "$out/ca.pem" "$out/router.pem" "$out/farm.pem" >/dev/null
echo "certificates in $out: ca.pem router.pem farm.pem (+ private keys *.key, keep them private)"
