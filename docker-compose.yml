# Full runs: `docker compose up`. A Zenoh router and one container per service, all connected to it, all from
# the project's own image (the router is `flo router`, so nothing has to be pulled but the base image).
# `eclipse/zenoh:1.10.2` with `command: ["-l", "tcp/0.0.0.0:7447"]` works as the router too, but with Zenoh's
# defaults: a link blocked 5 s closes and loses what it queued (`flo router` waits 15 s; common/bus.py).
# Where bridge networks are not allowed: `docker-compose -f docker-compose.yml -f docker-compose.host.yml up`.
# `make compose-test` (scripts/compose_test.py) runs it on a real engine; tests/test_compose.py starts every
# command below as a local subprocess (with this environment, the router endpoint pointed at a local router).
x-flo-image: &flo-image
  build:
    context: .
    # see the Dockerfile; scripts/compose_test.py sets them for a machine without registries
    args:
      BASE_IMAGE: ${FLO_BASE_IMAGE:-python:3.11-slim}
      APT_PACKAGES: ${FLO_APT_PACKAGES:-1}
      PIP_INDEX_URL: ${FLO_PIP_INDEX_URL:-https://pypi.org/simple}
      PIP_FIND_LINKS: ${FLO_PIP_FIND_LINKS:-}
      PIP_NO_INDEX: ${FLO_PIP_NO_INDEX:-}
  image: flo:latest
  restart: unless-stopped
  stop_grace_period: 10s

x-flo-service: &flo-service
  <<: *flo-image
  depends_on: [router]
  volumes:
    - ${FLO_DATA:-./data}:/data
    - ${FLO_RUNS:-./runs}:/runs

services:
  router:
    <<: *flo-image
    command: ["python", "-m", "flo", "router", "--listen", "tcp/0.0.0.0:7447"]
    # Its port is published to the host by docker-compose.override.yml, which a plain `docker compose up`
    # reads too: an engine refuses published ports on host networking, and an override cannot remove them.

  classifier:
    <<: *flo-service
    command: ["python", "-m", "services.classifier", "--checkpoint-dir", "/runs/classifier", "--goals-dir", "/runs/goals"]
    environment:
      FLO_ZENOH_MODE: client
      FLO_ZENOH_CONNECT: tcp/router:7447
      MUJOCO_GL: egl

  actors:
    <<: *flo-service
    command: ["python", "-m", "services.actors", "--domain", "rope"]
    environment:
      FLO_ZENOH_MODE: client
      FLO_ZENOH_CONNECT: tcp/router:7447
      MUJOCO_GL: egl
    deploy:
      replicas: 2

  learner:
    <<: *flo-service
    command: ["python", "-m", "services.learner", "--runs-dir", "/runs/learner"]
    environment:
      FLO_ZENOH_MODE: client
      FLO_ZENOH_CONNECT: tcp/router:7447
      MUJOCO_GL: egl

  planner:
    <<: *flo-service
    command: ["python", "-m", "services.planner", "--runs-dir", "/runs/planner"]
    environment:
      FLO_ZENOH_MODE: client
      FLO_ZENOH_CONNECT: tcp/router:7447
      MUJOCO_GL: egl
