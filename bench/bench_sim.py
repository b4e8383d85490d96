"""Batch simulator throughput: plant + firmware + mocap + offboard + links at 800 Hz.

Prints vehicle-steps per second at M = 1, 100 and 10 000 (hover under offboard control, mocap noise
on, gyro noise on, no recording). Not a test: run it and copy the figures into docs/performance.md.

    .venv/bin/python bench/bench_sim.py [--seconds 2]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from arena import sim
from vehicle import hummingbird as hb


def batch(m: int) -> sim.Batch:
    b = sim.new_batch(m, seeds=np.arange(m))
    b.mission["p0"][:, 2] = 1.0
    b.pp["gyro_noise"] = hb.GYRO_NOISE_DENSITY
    b.pp["rotor_drag"] = hb.ROTOR_DRAG
    sim.prepare(b)
    return b


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per size")
    ap.add_argument("--sizes", type=int, nargs="*", default=[1, 100, 10_000])
    args = ap.parse_args()
    sim.run(batch(2), 0.01)  # compile (or load the cache) outside the timing
    import numba

    print(f"cores: {os.cpu_count()}, numba threads: {numba.get_num_threads()}")
    for m in args.sizes:
        b = batch(m)
        steps = int(round(args.seconds / hb.DT))
        t0 = time.perf_counter()
        sim.run(b, args.seconds)
        wall = time.perf_counter() - t0
        rate = m * steps / wall
        rt = args.seconds / wall
        print(
            f"M = {m:>6}: {rate / 1e6:7.2f} M vehicle-steps/s  ({rt * m:10.0f} vehicle-seconds/s)"
        )


if __name__ == "__main__":
    main()
