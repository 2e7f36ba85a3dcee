# Full runs: `docker compose up`. A Zenoh router and one container per service, all connected to it.
# tests/test_compose.py starts every service command below as a local subprocess (with this environment, the
# router endpoint pointed at a local router), so this file cannot rot unnoticed.
x-flo-service: &flo-service
  build: .
  image: flo:latest
  depends_on: [zenoh]
  restart: unless-stopped
  stop_grace_period: 10s
  volumes:
    - ./data:/data
    - ./runs:/runs

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["-l", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]
    restart: unless-stopped

  classifier:
    <<: *flo-service
    command: ["python", "-m", "services.classifier", "--checkpoint-dir", "/runs/classifier", "--goals-dir", "/runs/goals"]
    environment:
      FLO_ZENOH_MODE: client
      FLO_ZENOH_CONNECT: tcp/zenoh:7447
      MUJOCO_GL: egl

  actors:
    <<: *flo-service
    command: ["python", "-m", "services.actors", "--domain", "rope"]
    environment:
      FLO_ZENOH_MODE: client
      FLO_ZENOH_CONNECT: tcp/zenoh:7447
      MUJOCO_GL: egl
    deploy:
      replicas: 2

  learner:
    <<: *flo-service
    command: ["python", "-m", "services.learner"]
    environment:
      FLO_ZENOH_MODE: client
      FLO_ZENOH_CONNECT: tcp/zenoh:7447
      MUJOCO_GL: egl

  planner:
    <<: *flo-service
    command: ["python", "-m", "services.planner"]
    environment:
      FLO_ZENOH_MODE: client
      FLO_ZENOH_CONNECT: tcp/zenoh:7447
      MUJOCO_GL: egl
