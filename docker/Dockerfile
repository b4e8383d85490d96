# One image for every role of the arena: router, mocap, offboard, dashboard, vehicle.
#   docker build -f docker/Dockerfile -t zenoh-arena .        (from the repository root)
#   docker compose -f docker/compose.yaml up --scale vehicle=12
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/var/cache/numba

WORKDIR /src
COPY . /src
RUN pip install . \
    && mkdir -p "$NUMBA_CACHE_DIR" \
    # compile every live kernel once at build time, so containers start flying at once
    && arena compile \
    && chmod -R a+rwX "$NUMBA_CACHE_DIR"

WORKDIR /
# Zenoh router port (only the router service listens)
EXPOSE 7447
ENTRYPOINT []
CMD ["arena", "--help"]
