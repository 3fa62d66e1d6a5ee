# Mutual TLS between every process, and the router published for nodes on other hosts:
#
#   docker/make-certs.sh docker/certs router hal-wb-001 hal-wb-002 service
#   docker compose -f docker/compose.yaml -f docker/compose.tls.yaml up --build
#
# The router speaks only tls/ (docker/zenoh-router-tls.json5) and accepts only peers with a
# certificate of docker/certs/ca.pem; each Settle process presents its own (--tls-cert/-key,
# --tls-mtls). A node on another host joins with its own certificate from the same CA:
#   settle hal ads ... --connect tls/<this host>:7447 --tls-ca ca.pem \
#       --tls-cert hal-x.pem --tls-key hal-x.key --tls-mtls
# (the router's certificate must name <this host>: add it to make-certs.sh's names).

x-certs: &certs
  volumes: ["./certs:/certs:ro"]

services:
  router:
    <<: *certs
    command: ["-c", "/etc/zenoh-router-tls.json5"]
    volumes: ["./certs:/certs:ro", "./zenoh-router-tls.json5:/etc/zenoh-router-tls.json5:ro"]
    ports: ["7447:7447"]   # published: without a certificate of our CA nobody gets in

  hal-wb-001:
    <<: *certs
    command: ["hal", "sim", "--machine", "wb-001", "--axis", "x",
              "--connect", "tls/router:7447", "--tls-ca", "/certs/ca.pem",
              "--tls-cert", "/certs/hal-wb-001.pem", "--tls-key", "/certs/hal-wb-001.key",
              "--tls-mtls"]
    healthcheck:
      test: ["CMD", "settle", "hal", "ping", "--machine", "wb-001", "--axis", "x",
             "--router", "tls/router:7447", "--timeout", "5", "--tls-ca", "/certs/ca.pem",
             "--tls-cert", "/certs/hal-wb-001.pem", "--tls-key", "/certs/hal-wb-001.key",
             "--tls-mtls"]

  hal-wb-002:
    <<: *certs
    command: ["hal", "sim", "--machine", "wb-002", "--axis", "x",
              "--connect", "tls/router:7447", "--tls-ca", "/certs/ca.pem",
              "--tls-cert", "/certs/hal-wb-002.pem", "--tls-key", "/certs/hal-wb-002.key",
              "--tls-mtls"]
    healthcheck:
      test: ["CMD", "settle", "hal", "ping", "--machine", "wb-002", "--axis", "x",
             "--router", "tls/router:7447", "--timeout", "5", "--tls-ca", "/certs/ca.pem",
             "--tls-cert", "/certs/hal-wb-002.pem", "--tls-key", "/certs/hal-wb-002.key",
             "--tls-mtls"]

  service:
    command: ["serve", "--host", "0.0.0.0", "--port", "8000",
              "--router", "tls/router:7447", "--runs-dir", "/data/runs",
              "--tls-ca", "/certs/ca.pem", "--tls-cert", "/certs/service.pem",
              "--tls-key", "/certs/service.key", "--tls-mtls"]
    volumes: ["settle-runs:/data/runs", "./certs:/certs:ro"]
