#!/usr/bin/env bash
# Build the stock Zenoh router, zenohd, of the same version as the installed eclipse-zenoh, from
# crates.io, into a cache outside the repository (reused while the version holds):
#   docker/zenohd.sh        prints the binary's path
# The cache is $ARENA_CACHE (default /var/cache/zenoh-arena, else ~/.cache/zenoh-arena when that is
# not writable). About 9 minutes on two cores.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
VERSION=$("$PY" -c 'import importlib.metadata as m; print(m.version("eclipse-zenoh"))')
CACHE=${ARENA_CACHE:-/var/cache/zenoh-arena}
mkdir -p "$CACHE" 2>/dev/null && [ -w "$CACHE" ] || CACHE=$HOME/.cache/zenoh-arena
BIN=$CACHE/zenohd-$VERSION/bin/zenohd
if [ ! -x "$BIN" ]; then
  echo "docker/zenohd.sh: building zenohd $VERSION into $CACHE (cargo install)" >&2
  CARGO_TARGET_DIR=$CACHE/cargo-target cargo install zenohd --version "=$VERSION" --locked \
    --root "$CACHE/zenohd-$VERSION" >&2
fi
echo "$BIN"
