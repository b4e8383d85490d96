# Override for a cgroup-v1 host with real-time group scheduling (docker/realtime.sh tells, and
# gives Docker the budget first; run it as root):
#   docker/realtime.sh && docker compose -f docker/compose.yaml -f docker/compose.realtime.yaml up --scale vehicle=12
# (a vehicles-only host: compose.vehicles.yaml with compose.vehicles.realtime.yaml)
# Each real-time service gets its share of real time on each CPU, per 10 ms: its measured use in
# the twelve-vehicle demo (a vehicle 7.6 % of one core, the router 32 %, mocap 26 %, offboard
# 18.5 %, spread over two CPUs) plus the same 13 %, so that twelve vehicles and the services fit
# in the 95 % that docker/realtime.sh gives: 12 x 4.3 % + 18 + 14.5 + 10.5 = 94.6 %. A service
# past its share in one period waits at most the rest of those 10 ms (a late step, never a 50 ms
# timeout by itself); more replicas than the budget holds fail to start with "invalid argument"
# on cpu.rt_runtime_us.
x-rt: &rt
  cpu_rt_period: 10ms

services:
  router:
    <<: *rt
    cpu_rt_runtime: 1800us
  mocap:
    <<: *rt
    cpu_rt_runtime: 1450us
  offboard:
    <<: *rt
    cpu_rt_runtime: 1050us
  vehicle:
    <<: *rt
    cpu_rt_runtime: 430us
