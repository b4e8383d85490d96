# Override: the stock Zenoh router (zenohd, image eclipse/zenoh) in place of `arena router`.
#   docker compose -f docker/compose.yaml -f docker/compose.zenohd.yaml up --build --scale vehicle=12
# Without a registry: docker/images.sh zenohd, then ARENA_ZENOHD_IMAGE=zenoh-arena-zenohd:1.10.2.
# The tag is the version of the eclipse-zenoh Python package the arena is built with (1.10.2), so
# router and clients speak the same protocol release. The image's entrypoint runs `/zenohd` with the
# command as its arguments (zenohd's own flags: -l/--listen, -e/--connect, --no-multicast-scouting;
# the REST plugin stays off unless --rest-http-port is given). Every other service is unchanged: they
# connect as clients to tcp/router:7447 and need nothing from the router but routing (the fault list
# is answered by the mocap and offboard services, not by the router). Secure as `arena router`:
# zenohd reads the configuration the `credentials` service writes (/state/zenohd.json5: the users'
# dictionary and the access control generated from the key schema).
services:
  router:
    image: ${ARENA_ZENOHD_IMAGE:-eclipse/zenoh:1.10.2}
    command: ["-c", "/state/zenohd.json5", "--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
