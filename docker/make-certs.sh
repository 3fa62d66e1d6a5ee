#!/bin/sh
# make-certs.sh DIR NAME... : a CA (DIR/ca.pem, DIR/ca.key) and, for each NAME, a certificate
# DIR/NAME.pem + key DIR/NAME.key signed by it, valid for the host name NAME, localhost and
# 127.0.0.1 (serverAuth and clientAuth: the same file serves a listener and, with mutual TLS,
# a connecting peer). An existing CA in DIR is reused, so later names join the same CA.
# For zenoh TLS between Settle processes (README, "Deployment"); keep ca.key off the machines.
set -eu
dir=$1
shift
mkdir -p "$dir"
days=${DAYS:-825}
if [ ! -f "$dir/ca.pem" ]; then
    openssl req -x509 -newkey rsa:2048 -nodes -days "$days" -subj "/CN=settle zenoh CA" \
        -keyout "$dir/ca.key" -out "$dir/ca.pem" 2>/dev/null
fi
for name in "$@"; do
    printf 'subjectAltName=DNS:%s,DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth,clientAuth\n' \
        "$name" > "$dir/$name.ext"
    openssl req -newkey rsa:2048 -nodes -subj "/CN=$name" \
        -keyout "$dir/$name.key" -out "$dir/$name.csr" 2>/dev/null
    openssl x509 -req -in "$dir/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
        -CAcreateserial -days "$days" -extfile "$dir/$name.ext" -out "$dir/$name.pem" 2>/dev/null
    rm -f "$dir/$name.csr" "$dir/$name.ext"
done
