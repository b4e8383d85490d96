# compose.realtime.yaml's shares for a vehicles-only host (compose.vehicles.yaml), on a cgroup-v1
# host with real-time group scheduling, after docker/realtime.sh:
#   docker compose -f docker/compose.vehicles.yaml -f docker/compose.vehicles.realtime.yaml up ...
services:
  router:
    cpu_rt_period: 10ms
    cpu_rt_runtime: 1800us
  vehicle:
    cpu_rt_period: 10ms
    cpu_rt_runtime: 430us
