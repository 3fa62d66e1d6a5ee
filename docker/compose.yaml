# A simulated plant of two wire bonders and the tuning service, joined by a zenoh router.
# Multicast scouting does not cross Docker's bridge network, so every process connects to
# the router explicitly. Zenoh shared memory stays off (HAL default): frames are small and
# /dev/shm is 64 MB in a container.
#
# Nothing but the service's HTTP port is published, and that on 127.0.0.1 only: the router
# and the nodes are reachable on the compose network alone, since anyone who reaches the
# router can command an axis. Joining nodes on other hosts needs the router's port published
# *with* zenoh TLS and user/password authentication or an access-control list: README,
# "Deployment".

x-settle: &settle
  image: settle-tuner:0.1.0   # one image for every Settle process, built once (hal-wb-001)
  restart: unless-stopped
  stop_grace_period: 30s      # SIGTERM: jobs end `interrupted`, logs closed, nodes stopped

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-l", "tcp/0.0.0.0:7447"]
    restart: unless-stopped

  hal-wb-001:
    <<: *settle
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["hal", "sim", "--machine", "wb-001", "--axis", "x",
              "--connect", "tcp/router:7447", "--listen", "tcp/0.0.0.0:7448"]
    healthcheck:
      test: ["CMD", "settle", "hal", "ping", "--machine", "wb-001", "--axis", "x",
             "--router", "tcp/router:7447", "--timeout", "5"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 30s
    depends_on: {router: {condition: service_started}}

  hal-wb-002:
    <<: *settle
    command: ["hal", "sim", "--machine", "wb-002", "--axis", "x",
              "--connect", "tcp/router:7447", "--listen", "tcp/0.0.0.0:7448"]
    healthcheck:
      test: ["CMD", "settle", "hal", "ping", "--machine", "wb-002", "--axis", "x",
             "--router", "tcp/router:7447", "--timeout", "5"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 30s
    depends_on: {router: {condition: service_started}, hal-wb-001: {condition: service_started}}

  service:
    <<: *settle
    command: ["serve", "--host", "0.0.0.0", "--port", "8000",
              "--router", "tcp/router:7447", "--runs-dir", "/data/runs"]
    environment:
      SETTLE_API_TOKEN: ${SETTLE_API_TOKEN:-}
    ports: ["127.0.0.1:8000:8000"]
    volumes: ["settle-runs:/data/runs"]
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=5)"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 20s
    depends_on:
      router: {condition: service_started}
      hal-wb-001: {condition: service_healthy}
      hal-wb-002: {condition: service_healthy}

volumes:
  settle-runs: {}
