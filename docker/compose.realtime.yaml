# Override for a cgroup-v1 host with real-time group scheduling (docker/realtime.sh tells, and
# gives Docker the budget first; run it as root):
#   docker/realtime.sh && docker compose -f docker/compose.yaml -f docker/compose.realtime.yaml up --scale vehicle=12
# (a vehicles-only host: compose.vehicles.yaml with compose.vehicles.realtime.yaml)
# Each real-time service gets its share of real time on each CPU, per 10 ms, sized from their
# measured use in the twelve-vehicle demo (a vehicle 7.7 % of one core, the router 33 %, mocap
# 27 %, offboard 17 %, spread over two CPUs) so that twelve vehicles and the services fit in the
# 95 % that docker/realtime.sh gives: 12 x 4 % + 20 + 15 + 12 = 95 %, the headroom going to the
# services every vehicle's 50 ms timeouts hang on (with 4.5 % per vehicle and the services at
# their bare use, 18 / 14 / 9 %, vehicles stumbled and landed). A service past its share in
# one period waits at most the rest of those 10 ms (a late step, never a 50 ms timeout); more
# replicas than the budget holds fail to start with "invalid argument" on cpu.rt_runtime_us.
x-rt: &rt
  cpu_rt_period: 10ms

services:
  router:
    <<: *rt
    cpu_rt_runtime: 2000us
  mocap:
    <<: *rt
    cpu_rt_runtime: 1500us
  offboard:
    <<: *rt
    cpu_rt_runtime: 1200us
  vehicle:
    <<: *rt
    cpu_rt_runtime: 400us
