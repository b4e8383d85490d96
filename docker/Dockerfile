# One image for every role of the arena: router, mocap, offboard, dashboard, vehicle.
#   docker build -f docker/Dockerfile -t zenoh-arena .        (from the repository root; PyPI)
#   docker/images.sh                                          (no registry: a local base, wheels)
# BASE is any Debian-like image with Python >= 3.11 and venv; WHEELS, a folder of the build context
# holding the project's wheel and its dependencies (docker/images.sh makes .wheels/), installs
# offline instead of from PyPI. The install stage's copy of the sources and wheels stays behind.
ARG BASE=python:3.11-slim

FROM ${BASE} AS install
ARG WHEELS=
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/var/cache/numba \
    PATH=/opt/arena/bin:$PATH
COPY . /src
RUN python3 -m venv /opt/arena \
    && if [ -n "$WHEELS" ]; then \
         /opt/arena/bin/pip install --no-index --find-links "/src/$WHEELS" zenoh-arena; \
       else \
         /opt/arena/bin/pip install /src; \
       fi \
    && mkdir -p "$NUMBA_CACHE_DIR" \
    # compile every live kernel once at build time, so containers start flying at once
    && cd / && arena compile \
    && chmod -R a+rwX "$NUMBA_CACHE_DIR"

FROM ${BASE}
ENV PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/var/cache/numba \
    PATH=/opt/arena/bin:$PATH
COPY --from=install /opt/arena /opt/arena
COPY --from=install /var/cache/numba /var/cache/numba
WORKDIR /
# Zenoh router port (only the router service listens)
EXPOSE 7447
ENTRYPOINT []
CMD ["arena", "--help"]
