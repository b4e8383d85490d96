# Override for the ground station of a two-host arena: publish the router's port 7447 on every
# interface of this host, so the vehicles host's router (docker/compose.vehicles.yaml) can link to it.
#   docker compose -f docker/compose.yaml -f docker/compose.ground.yaml up --build --scale vehicle=12
# Works with compose.zenohd.yaml too (add both). The router admits only the arena's users; to
# publish on one interface only, write "10.0.0.5:7447:7447" (that interface's address) instead.
services:
  router:
    ports: ["7447:7447"]
