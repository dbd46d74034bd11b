#!/usr/bin/env bash
# Make a private certificate authority and one certificate per role for the multi-host rig's
# mutual-TLS Zenoh links (docs/deployment.md).
#
#   deploy/multihost/make-certs.sh OUT_DIR [ROLE=ADDRESS ...]
#
# Roles default to the example address plan of docs/deployment.md:
#   host=10.213.0.1 camera=10.213.0.2 array=10.213.0.3 operator=10.213.0.1
# Each certificate has CN = the role name (the router's access-control policy matches it:
# deploy/multihost/host-router.json5) and a subjectAltName with the role's address (the
# router's is checked by every client when it connects: verify_name_on_connect). All
# certificates can serve as client and server (extendedKeyUsage serverAuth, clientAuth).
#
# Writes OUT_DIR/ca.pem, OUT_DIR/ca.key and OUT_DIR/<role>.pem, OUT_DIR/<role>.key (keys 0600).
# Copy ca.pem and a role's own pair to that role's machine only; keep ca.key offline.
# Never commit the output: private keys do not belong in the repository.
set -euo pipefail

usage() {
    echo "usage: $0 OUT_DIR [ROLE=ADDRESS ...]   (ROLE: letters, digits, '-', '_'; ADDRESS: IPv4, IPv6 or DNS name)" >&2
    exit 2
}

[[ $# -ge 1 ]] || usage
out=$1
shift
days=${ACOUSTRAP_CERT_DAYS:-825}
[[ $days =~ ^[0-9]+$ && $days -ge 1 ]] || { echo "$0: ACOUSTRAP_CERT_DAYS = '$days': must be a positive whole number of days" >&2; exit 2; }

declare -a roles
if [[ $# -eq 0 ]]; then
    roles=(host=10.213.0.1 camera=10.213.0.2 array=10.213.0.3 operator=10.213.0.1)
else
    roles=("$@")
fi

san_for() {  # "10.0.0.1" -> "IP:10.0.0.1", "pc.lab" -> "DNS:pc.lab"
    local addr=$1
    if [[ $addr =~ ^[0-9]+\.[0-9]+\.[0-9]+\.[0-9]+$ || $addr == *:* ]]; then
        echo "IP:$addr"
    elif [[ $addr =~ ^[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?$ ]]; then
        echo "DNS:$addr"
    else
        return 1
    fi
}

for spec in "${roles[@]}"; do
    role=${spec%%=*}
    addr=${spec#*=}
    if [[ $spec != *=* || ! $role =~ ^[A-Za-z0-9_-]+$ || -z $addr ]]; then
        echo "$0: argument '$spec': expected ROLE=ADDRESS (e.g. camera=10.213.0.2)" >&2
        exit 2
    fi
    san_for "$addr" >/dev/null || { echo "$0: role '$role': address '$addr' is not an IP address or DNS name" >&2; exit 2; }
done

mkdir -p "$out"
umask 077

if [[ ! -f $out/ca.pem ]]; then
    openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
        -keyout "$out/ca.key" -out "$out/ca.pem" -days "$days" -subj "/CN=acoustrap rig CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi

for spec in "${roles[@]}"; do
    role=${spec%%=*}
    addr=${spec#*=}
    san=$(san_for "$addr")
    ext=$(mktemp)
    trap 'rm -f "$ext"' EXIT
    printf '%s\n' "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature,keyEncipherment" \
        "extendedKeyUsage=serverAuth,clientAuth" \
        "subjectAltName=$san" >"$ext"
    openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
        -keyout "$out/$role.key" -out "$out/$role.csr" -subj "/CN=$role" 2>/dev/null
    openssl x509 -req -in "$out/$role.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
        -CAcreateserial -out "$out/$role.pem" -days "$days" -extfile "$ext" 2>/dev/null
    rm -f "$out/$role.csr" "$ext"
    echo "$out/$role.pem: CN=$role, subjectAltName=$san"
done
chmod 0644 "$out"/*.pem
