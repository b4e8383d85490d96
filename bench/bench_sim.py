"""Batch simulator throughput: plant + firmware + mocap + offboard + links at 800 Hz.

Prints vehicle-steps per second at M = 1, 100 and 10 000 (hover under offboard control, mocap noise
on, gyro noise on, no recording). Not a test: run it and copy the figures into docs/performance.md.
Target for the aided profile: within 20 % of the paper profile's vehicle-steps/s at M = 10 000.

``--firmware paper|aided`` picks the firmware profile (default: paper, the paper's Sec. IV). The
aided one is the [firmware.aided] defaults (vehicle.config.firmware_fields) on every vehicle, with
the plant's accelerometer noise on (hb.ACCEL_NOISE_DENSITY). ``--both`` times the paper and then
the aided profile at each size and prints them on one line: the paper figures as without
``--both``, then the aided ones and aided / paper.

    .venv/bin/python bench/bench_sim.py [--seconds 2] [--sizes 1 100 10000]
        [--firmware paper|aided] [--both]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from arena import sim
from vehicle import hummingbird as hb
from vehicle.config import PROFILES, Firmware, firmware_fields


def batch(m: int, profile: str = "paper") -> sim.Batch:
    b = sim.new_batch(m, seeds=np.arange(m))
    b.mission["p0"][:, 2] = 1.0
    b.pp["gyro_noise"] = hb.GYRO_NOISE_DENSITY
    b.pp["rotor_drag"] = hb.ROTOR_DRAG
    if profile == "aided":
        for name, value in firmware_fields(Firmware(), "aided").items():
            b.fp[name] = value
        b.pp["accel_noise"] = hb.ACCEL_NOISE_DENSITY
    sim.prepare(b)
    return b


def rate(m: int, seconds: float, profile: str) -> tuple[float, float]:
    """(vehicle-steps/s, vehicle-seconds/s) of M vehicles flying ``profile`` for ``seconds``."""
    b = batch(m, profile)
    steps = int(round(seconds / hb.DT))
    t0 = time.perf_counter()
    sim.run(b, seconds)
    wall = time.perf_counter() - t0
    return m * steps / wall, seconds / wall * m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per size")
    ap.add_argument("--sizes", type=int, nargs="*", default=[1, 100, 10_000])
    ap.add_argument("--firmware", choices=PROFILES, default="paper", help="firmware profile")
    ap.add_argument("--both", action="store_true", help="time paper and aided at each size")
    args = ap.parse_args()
    profiles = PROFILES if args.both else (args.firmware,)
    for p in profiles:
        sim.run(batch(2, p), 0.01)  # compile (or load the cache) outside the timing
    import numba

    print(f"cores: {os.cpu_count()}, numba threads: {numba.get_num_threads()}")
    for m in args.sizes:
        figs = {p: rate(m, args.seconds, p) for p in profiles}
        parts = []
        for p in profiles:
            r, vs = figs[p]
            tag = "" if p == "paper" else f"{p}: "
            parts.append(f"{tag}{r / 1e6:7.2f} M vehicle-steps/s  ({vs:10.0f} vehicle-seconds/s)")
        line = f"M = {m:>6}: " + "  |  ".join(parts)
        if args.both:
            line += f"  |  aided / paper {figs['aided'][0] / figs['paper'][0]:.2f}"
        print(line)


if __name__ == "__main__":
    main()
