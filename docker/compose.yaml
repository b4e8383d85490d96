# The live arena as containers: one image, one service per role.
#   docker compose -f docker/compose.yaml up --build --scale vehicle=12
# Each vehicle replica takes its id from its container (`--id auto`: replica n -> v<n>), so any
# --scale gives distinct ids with no hand editing. Inside the compose network the router listens on
# every interface of its container; only the dashboard's port is published, on loopback.
# Overrides (add with a further -f):
#   compose.zenohd.yaml  the stock eclipse/zenoh router (zenohd) instead of `arena router`
#   compose.ground.yaml  publish the router's 7447 so a second host (compose.vehicles.yaml) can link
# The image is built by the mocap service (always ours), not the router, so an override can swap
# the router's image without inheriting a build section.
# Secure: the one-shot `credentials` service creates the arena's users in the volume `state`
# (mounted at /state in every service, ARENA_STATE_DIR), and every role finds its own there; the
# router admits only them. `docker compose exec offboard arena inject ...` finds them too.

x-state: &state
  environment:
    ARENA_STATE_DIR: /state
    ARENA_CONNECT: tcp/router:7447  # `docker compose exec offboard arena status` needs no option
  volumes: ["state:/state"]

x-after-credentials: &after-credentials
  credentials:
    condition: service_completed_successfully

services:
  credentials:
    image: zenoh-arena:latest
    command: ["arena", "credentials", "--zenohd", "tcp/0.0.0.0:7447"]
    <<: *state
    restart: "no"

  router:
    image: zenoh-arena:latest
    command: ["arena", "router", "--listen", "tcp/0.0.0.0:7447"]
    <<: *state
    depends_on: *after-credentials
    cap_add: ["SYS_NICE"]  # SCHED_FIFO for its loops and Zenoh threads
    restart: unless-stopped

  mocap:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: zenoh-arena:latest
    command: ["arena", "mocap", "--connect", "tcp/router:7447"]
    <<: *state
    depends_on: ["router"]
    cap_add: ["SYS_NICE"]  # SCHED_FIFO for its loops and Zenoh threads
    restart: unless-stopped

  offboard:
    image: zenoh-arena:latest
    command: ["arena", "offboard", "--mission", "circle", "--speed", "1.0", "--connect", "tcp/router:7447"]
    <<: *state
    depends_on: ["router"]
    cap_add: ["SYS_NICE"]  # SCHED_FIFO for its loops and Zenoh threads
    restart: unless-stopped

  dashboard:
    image: zenoh-arena:latest
    command: ["arena", "dashboard", "--host", "0.0.0.0", "--port", "8080", "--connect", "tcp/router:7447"]
    <<: *state
    depends_on: ["router"]
    ports: ["127.0.0.1:${ARENA_DASHBOARD_PORT:-8080}:8080"]
    restart: unless-stopped

  vehicle:
    image: zenoh-arena:latest
    command: ["arena", "vehicle", "--id", "auto", "--connect", "tcp/router:7447"]
    <<: *state
    depends_on: ["router"]
    cap_add: ["SYS_NICE"]  # SCHED_FIFO for its loops and Zenoh threads
    restart: unless-stopped

volumes:
  state: {}
