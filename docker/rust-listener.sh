#!/usr/bin/env bash
# Build docker/rust-listener (a Rust Zenoh client printing the vehicles' telemetry) with cargo,
# its target folder in a cache outside the repository ($ARENA_CACHE, default
# /var/cache/zenoh-arena); prints the binary's path. About 4.5 minutes on two cores the first time.
set -euo pipefail
cd "$(dirname "$0")/rust-listener"
CACHE=${ARENA_CACHE:-/var/cache/zenoh-arena}
mkdir -p "$CACHE" 2>/dev/null && [ -w "$CACHE" ] || CACHE=$HOME/.cache/zenoh-arena
CARGO_TARGET_DIR=$CACHE/rust-listener-target cargo build --release --locked --quiet >&2
echo "$CACHE/rust-listener-target/release/arena-listener"
