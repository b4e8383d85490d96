"""One vehicle's onboard cycle (firmware + plant) at M = 1, as a vehicle process calls it.

Times vehicle.onboard.cycle_all from Python (call overhead included) over many steps and prints
the mean and the 99th percentile in microseconds. Target: <= 50 us.

    .venv/bin/python bench/bench_step.py
"""

from __future__ import annotations

import time

import numpy as np

from vehicle import firmware, onboard, plant
from vehicle import hummingbird as hb


def main(n: int = 50_000) -> None:
    fw, fp = firmware.new(1, flying=True)
    pp = plant.PLANT_PARAMS.new(1, gyro_noise=hb.GYRO_NOISE_DENSITY, rotor_drag=hb.ROTOR_DRAG)
    ps = plant.hover_state(1, 1.0)
    firmware.receive_command(fw[0], fp[0], 1, hb.G, 0.0, 0.0, 0.0, True, 0.0)
    onboard.cycle_all(fw, fp, ps, pp, 0.0)  # compile / load cache
    dts = np.empty(n)
    for k in range(n):
        t0 = time.perf_counter_ns()
        onboard.cycle_all(fw, fp, ps, pp, k * hb.DT)
        dts[k] = time.perf_counter_ns() - t0
    us = dts / 1e3
    print(
        f"firmware + plant step, M = 1: mean {us.mean():.2f} us, p50 {np.percentile(us, 50):.2f}"
        f" us, p99 {np.percentile(us, 99):.2f} us, max {us.max():.1f} us over {n} steps"
    )


if __name__ == "__main__":
    main()
