# Full runs: `docker compose up`. A Zenoh router and one container per service, all connected to it, all from
# the project's own image (the router is `flo router`, so nothing has to be pulled but the base image).
# `eclipse/zenoh:1.10.2` with `command: ["-l", "tcp/0.0.0.0:7447"]` works as the router too.
# Where bridge networks are not allowed: `docker-compose -f docker-compose.yml -f docker-compose.host.yml up`.
# tests/test_compose.py starts every command below as a local subprocess (with this environment, the router
# endpoint pointed at a local router), so this file cannot rot unnoticed.
x-flo-image: &flo-image
  build:
    context: .
    # BASE_IMAGE, PIP_INDEX_URL, PIP_FIND_LINKS, TORCH_INDEX: see the Dockerfile
    args:
      BASE_IMAGE: ${FLO_BASE_IMAGE:-python:3.11-slim}
  image: flo:latest
  restart: unless-stopped
  stop_grace_period: 10s

x-flo-service: &flo-service
  <<: *flo-image
  depends_on: [router]
  volumes:
    - ./data:/data
    - ./runs:/runs

services:
  router:
    <<: *flo-image
    command: ["python", "-m", "flo", "router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]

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
    command: ["python", "-m", "services.planner"]
    environment:
      FLO_ZENOH_MODE: client
      FLO_ZENOH_CONNECT: tcp/router:7447
      MUJOCO_GL: egl
