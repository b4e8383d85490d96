#!/usr/bin/env bash
# Give Docker's containers a real-time budget, on a host that needs one (run as root):
#   docker/realtime.sh [RUNTIME_US]     default 950000 (the most the kernel allows) of every 1000000 us, on each CPU
# On a cgroup-v1 kernel with real-time group scheduling (cpu.rt_runtime_us in the cpu
# controller), a task may take SCHED_FIFO only while its cgroup has real-time runtime, and Docker
# gives its parent cgroup (and so every container) none unless dockerd runs with
# --cpu-rt-runtime. This script gives that parent the budget instead (the same file dockerd would
# write), and docker/compose.realtime.yaml hands each real-time service its share of it. Elsewhere
# (cgroup v2, or no real-time group scheduling) there is nothing to do: cap_add SYS_NICE suffices.
set -euo pipefail
CPU=/sys/fs/cgroup/cpu
RUNTIME=${1:-950000}
say() { echo "docker/realtime.sh: $*" >&2; }

case "$RUNTIME" in
  '' | *[!0-9]*) say "RUNTIME_US must be a whole number of microseconds, not '$RUNTIME'"; exit 2 ;;
esac
if [ "$RUNTIME" -gt 950000 ]; then
  say "RUNTIME_US $RUNTIME is past what the kernel allows real-time groups (950000 of 1000000)"
  exit 2
fi
if [ ! -f "$CPU/cpu.rt_runtime_us" ]; then
  say "no cgroup-v1 real-time group scheduling on this host: nothing to do"
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  say "needs root: it writes $CPU/docker/cpu.rt_runtime_us"
  exit 1
fi
mkdir -p "$CPU/docker"
have=$(cat "$CPU/docker/cpu.rt_runtime_us")
if [ "$have" -lt "$RUNTIME" ]; then
  echo "$RUNTIME" >"$CPU/docker/cpu.rt_runtime_us"
fi
say "Docker's containers may use $(cat "$CPU/docker/cpu.rt_runtime_us") us of real time per" \
  "$(cat "$CPU/docker/cpu.rt_period_us") us on each CPU"
