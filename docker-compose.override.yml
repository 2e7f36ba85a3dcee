# Read by a plain `docker compose up` beside docker-compose.yml (and not with explicit -f files, as for
# docker-compose.host.yml): the router's port on the host, for clients there (`flo status --connect
# tcp/127.0.0.1:7447`, notebooks) and services on other machines.
services:
  router:
    ports: ["7447:7447"]
