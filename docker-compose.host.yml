# Host networking, for engines where bridge networks are not allowed:
#   docker-compose -f docker-compose.yml -f docker-compose.host.yml up
# Every container shares the host's network; the services reach the router on 127.0.0.1.
services:
  router:
    network_mode: host  # its published port is moot: it listens on the host's 7447 itself
  classifier:
    network_mode: host
    environment:
      FLO_ZENOH_CONNECT: tcp/127.0.0.1:7447
  actors:
    network_mode: host
    environment:
      FLO_ZENOH_CONNECT: tcp/127.0.0.1:7447
  learner:
    network_mode: host
    environment:
      FLO_ZENOH_CONNECT: tcp/127.0.0.1:7447
  planner:
    network_mode: host
    environment:
      FLO_ZENOH_CONNECT: tcp/127.0.0.1:7447
