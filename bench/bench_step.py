"""One vehicle's onboard cycle (firmware + plant) at M = 1, as a vehicle process calls it.

Times vehicle.onboard.cycle_all from Python (call overhead included) over many steps and prints
the mean and the 99th percentile in microseconds. Targets: <= 50 us; <= 5 us with the aided
profile.

The vehicle flies in OFFBOARD throughout: before each (timed) step it receives a fresh hover
command, outside the timing, as a vehicle process does between steps. (Without one, the firmware
would leave OFFBOARD after cmd_timeout, 41 steps, and the rest of the run would time an idle
vehicle.)

``--firmware paper|aided`` picks the firmware profile (default: paper, the paper's Sec. IV). The
aided one is the [firmware.aided] defaults (vehicle.config.firmware_fields) with the plant's
accelerometer noise on (hb.ACCEL_NOISE_DENSITY). ``--both`` measures the paper and then the aided
profile in one run and prints one line for each (the paper line as without ``--both``) and their
ratio.

    .venv/bin/python bench/bench_step.py [--firmware paper|aided] [--both] [--steps 50000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from vehicle import firmware, onboard, plant
from vehicle import hummingbird as hb
from vehicle.config import PROFILES, Firmware, firmware_fields
from vehicle.phases import OFFBOARD


def measure(profile: str, n: int) -> np.ndarray:
    """The wall time (us) of n cycle_all calls for one vehicle flying with ``profile``."""
    fw, fp = firmware.new(1, flying=True)
    pp = plant.PLANT_PARAMS.new(1, gyro_noise=hb.GYRO_NOISE_DENSITY, rotor_drag=hb.ROTOR_DRAG)
    if profile == "aided":
        for name, value in firmware_fields(Firmware(), "aided").items():
            fp[name] = value
        pp["accel_noise"] = hb.ACCEL_NOISE_DENSITY
    ps = plant.hover_state(1, 1.0)
    fw0, fp0 = fw[0], fp[0]
    firmware.receive_command(fw0, fp0, 1, hb.G, 0.0, 0.0, 0.0, True, 0.0)
    onboard.cycle_all(fw, fp, ps, pp, 0.0)  # compile / load cache
    dts = np.empty(n)
    for k in range(n):
        t = (k + 1) * hb.DT
        firmware.receive_command(fw0, fp0, k + 2, hb.G, 0.0, 0.0, 0.0, True, t)
        t0 = time.perf_counter_ns()
        onboard.cycle_all(fw, fp, ps, pp, t)
        dts[k] = time.perf_counter_ns() - t0
    if int(fw0["phase"]) != OFFBOARD:
        raise RuntimeError(f"{profile}: the vehicle left OFFBOARD (phase {int(fw0['phase'])})")
    return dts / 1e3


def report(us: np.ndarray, label: str = "") -> None:
    print(
        f"firmware + plant step, M = 1{label}: mean {us.mean():.2f} us, p50"
        f" {np.percentile(us, 50):.2f} us, p99 {np.percentile(us, 99):.2f} us, max"
        f" {us.max():.1f} us over {us.size} steps"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--firmware", choices=PROFILES, default="paper", help="firmware profile")
    ap.add_argument("--both", action="store_true", help="measure paper and aided in one run")
    ap.add_argument("--steps", type=int, default=50_000, help="timed steps per profile")
    args = ap.parse_args()
    profiles = PROFILES if args.both else (args.firmware,)
    us = {p: measure(p, args.steps) for p in profiles}
    for p in profiles:
        report(us[p], "" if p == "paper" else f", {p}")
    if args.both:
        a, b = us["aided"], us["paper"]
        print(
            f"aided / paper: mean {a.mean() / b.mean():.2f}, p50"
            f" {np.percentile(a, 50) / np.percentile(b, 50):.2f},"
            f" p99 {np.percentile(a, 99) / np.percentile(b, 99):.2f}"
        )


if __name__ == "__main__":
    main()
