# A second host that runs vehicles only, joining the fleet of a ground station running
# docker/compose.yaml with docker/compose.ground.yaml (which publishes the ground router's 7447):
#   GROUND_HOST=10.0.0.5 docker compose -p zenoh-arena-air -f docker/compose.vehicles.yaml up --scale vehicle=12
# This host's vehicles use this host's router, which links to the ground station's router (retrying
# until it answers, so either side may start first). Replica n takes the id v<n + ARENA_ID_OFFSET>
# (`--id auto`); the offset defaults to 16, so v17..v28 here never repeat the ground's v01..v16 and
# land on their own spawn pads (32 in all). A third host needs its own offset: ARENA_ID_OFFSET=32
# GROUND_HOST=... docker compose ... (ids v33.., sharing pads with v01..).
# Secure: this host uses a copy of the ground station's state directory (its users: the router
# links to the ground's as the user `router`), bind-mounted from ARENA_STATE_DIR.

x-state: &state
  volumes: ["${ARENA_STATE_DIR:?copy the ground station's state directory here and name it}:/state:ro"]

services:
  router:
    image: zenoh-arena:latest
    command: ["arena", "router", "--listen", "tcp/0.0.0.0:7447", "--connect", "tcp/${GROUND_HOST:?set GROUND_HOST to the ground station host}:7447"]
    environment:
      ARENA_STATE_DIR: /state
    <<: *state
    cap_add: ["SYS_NICE"]  # SCHED_FIFO for its loops and Zenoh threads
    restart: unless-stopped

  vehicle:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: zenoh-arena:latest
    command: ["arena", "vehicle", "--id", "auto", "--connect", "tcp/router:7447"]
    environment:
      ARENA_ID_OFFSET: "${ARENA_ID_OFFSET:-16}"
      ARENA_STATE_DIR: /state
      ARENA_CONNECT: tcp/router:7447
    <<: *state
    depends_on: ["router"]
    cap_add: ["SYS_NICE"]  # SCHED_FIFO for its loops and Zenoh threads
    restart: unless-stopped
