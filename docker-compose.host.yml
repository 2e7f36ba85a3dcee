# Host networking, for engines where bridge networks are not allowed:
#   docker-compose -f docker-compose.yml -f docker-compose.host.yml up
# Every container shares the host's network; the services reach the router on 127.0.0.1, at
# FLO_ROUTER_PORT (default 7447). Builds run on the host's network too (scripts/compose_test.py serves its
# wheelhouse there).
x-host-build: &host-build
  context: .
  network: host

services:
  router:
    build: *host-build
    network_mode: host  # its published port is moot: it listens on the host's port itself
    command: ["python", "-m", "flo", "router", "--listen", "tcp/0.0.0.0:${FLO_ROUTER_PORT:-7447}"]
  classifier:
    build: *host-build
    network_mode: host
    environment:
      FLO_ZENOH_CONNECT: tcp/127.0.0.1:${FLO_ROUTER_PORT:-7447}
  actors:
    build: *host-build
    network_mode: host
    environment:
      FLO_ZENOH_CONNECT: tcp/127.0.0.1:${FLO_ROUTER_PORT:-7447}
  learner:
    build: *host-build
    network_mode: host
    environment:
      FLO_ZENOH_CONNECT: tcp/127.0.0.1:${FLO_ROUTER_PORT:-7447}
  planner:
    build: *host-build
    network_mode: host
    environment:
      FLO_ZENOH_CONNECT: tcp/127.0.0.1:${FLO_ROUTER_PORT:-7447}
