#!/usr/bin/env bash
# Build the arena's images on a machine with a Docker engine and no container registry.
#   docker/images.sh            base image (if missing or stale), wheels, zenoh-arena:latest
#   docker/images.sh base       the base image only
#   docker/images.sh zenohd     zenoh-arena-zenohd:<version>: the stock router (docker/zenohd.sh
#                               builds it, about 9 minutes the first time) on the base
# 1. Base: debootstrap a minimal Debian bookworm (Python 3.11, venv) into a folder and
#    `docker import` it as zenoh-arena-base:bookworm, labelled with this script's recipe hash; an
#    image with the same label is reused. Needs root and Debian's debootstrap (installed if absent).
# 2. Wheels: this host's pip builds the project's wheel and its dependencies into .wheels/, so the
#    image build installs offline (nothing in a container reaches out).
# 3. The arena image: docker/Dockerfile on that base with those wheels.
# With a registry, none of this is needed: `docker compose -f docker/compose.yaml up --build`
# builds on python:3.11-slim and installs from PyPI.
set -euo pipefail
cd "$(dirname "$0")/.."

BASE=${ARENA_BASE:-zenoh-arena-base:bookworm}
SUITE=bookworm
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
PACKAGES=python3,python3-venv,ca-certificates,procps,iproute2
RECIPE=$(printf '%s\n' "$SUITE" "$PACKAGES" "$(sha256sum "$0" | cut -c1-16)" | sha256sum | cut -c1-16)
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3

say() { echo "docker/images.sh: $*" >&2; }

base() {
  if [ "$(docker image inspect -f '{{index .Config.Labels "arena.recipe"}}' "$BASE" 2>/dev/null)" = "$RECIPE" ]; then
    say "base $BASE is current (recipe $RECIPE)"
    return
  fi
  command -v debootstrap >/dev/null || {
    say "installing debootstrap"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap) >/dev/null
  }
  local root t0
  t0=$(date +%s)
  root=$(mktemp -d /var/tmp/arena-base.XXXXXX)
  trap 'rm -rf "$root"' RETURN
  say "debootstrap $SUITE into $root"
  debootstrap --variant=minbase --include="$PACKAGES" "$SUITE" "$root" "$MIRROR" >/dev/null
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
  tar -C "$root" -c . | docker import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change "LABEL arena.recipe=$RECIPE" \
    --change 'CMD ["/bin/bash"]' - "$BASE" >/dev/null
  say "base $BASE built in $(( $(date +%s) - t0 )) s, $(docker image inspect -f '{{.Size}}' "$BASE" | awk '{printf "%.0f MB", $1/1e6}')"
}

wheels() {
  local t0
  t0=$(date +%s)
  rm -rf .wheels
  "$PY" -m pip wheel -q --wheel-dir .wheels . >/dev/null
  rm -rf build
  say "wheels in .wheels/ ($(ls .wheels | wc -l) files) in $(( $(date +%s) - t0 )) s"
}

image() {
  local t0
  t0=$(date +%s)
  docker build -q -f docker/Dockerfile --build-arg BASE="$BASE" --build-arg WHEELS=.wheels \
    -t zenoh-arena:latest . >/dev/null
  say "zenoh-arena:latest built in $(( $(date +%s) - t0 )) s, $(docker image inspect -f '{{.Size}}' zenoh-arena:latest | awk '{printf "%.0f MB", $1/1e6}')"
}

zenohd() {
  local bin version ctx t0
  t0=$(date +%s)
  bin=$(docker/zenohd.sh)
  version=$("$PY" -c 'import importlib.metadata as m; print(m.version("eclipse-zenoh"))')
  ctx=$(mktemp -d)
  trap 'rm -rf "$ctx"' RETURN
  cp "$bin" "$ctx/zenohd"
  docker build -q -f docker/Dockerfile.zenohd --build-arg BASE="$BASE" \
    -t "zenoh-arena-zenohd:$version" "$ctx" >/dev/null
  say "zenoh-arena-zenohd:$version built in $(( $(date +%s) - t0 )) s"
}

case "${1:-all}" in
  base) base ;;
  zenohd) base; zenohd ;;
  all) base; wheels; image ;;
  *) say "unknown step ${1} (base, zenohd, all)"; exit 2 ;;
esac
