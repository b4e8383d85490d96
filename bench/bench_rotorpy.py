"""RotorPy's simulation throughput, the peer figures beside bench/bench_sim.py's.

Times RotorPy (https://github.com/spencerfolk/rotorpy) flying AscTec Hummingbirds
(rotorpy.vehicles.hummingbird_params) that hover at (0, 0, 1) m from rest at hover rotor speed,
under RotorPy's own SE(3) geometric controller, stepped at 800 Hz (t_step = 1/800 s, as ours), on
the CPU, no wind, no rendering, no plotting, never stopping early (terminate=False):

- M = 1: ``rotorpy.simulate.simulate`` (what ``Environment.run`` calls): ``Multirotor`` with its
  aerodynamics on, integrated by scipy's ``solve_ivp`` RK45 (adaptive) over each step;
  ``SE3Control``; the default IMU (noisy and noise-free readings, as ``simulate`` takes both) and
  motion capture (noise on, no artifacts, as ``Environment`` sets it up), the controller fed the
  true state; ``NullEstimator``.
- M > 1: ``rotorpy.simulate.simulate_batch``: ``BatchedMultirotor`` (torch, aerodynamics on)
  integrated by torchdiffeq over each step with ``--integrator`` (dopri5, RotorPy's default,
  adaptive; or rk4, one fixed step of t_step); ``BatchedSE3Control``; ``BatchedImu``; the
  world-bounds check. ``simulate_batch`` has no motion capture or estimator. torch runs on
  ``--threads`` threads, 1 by default as RotorPy's examples/benchmark_batched_simulation.py
  sets it: on a busy 2-core host 2 threads ran up to 4 times slower than 1, never faster.

Both keep the whole history of states, commands and IMU readings in memory (the API does; that is
all the logging there is, and its stacking into arrays at the end is timed), so memory grows
with M x steps: about 1.5 GB per 100 steps at M = 10 000, hence the short default --seconds.
Building the vehicles, controller and sensors is not timed; a short run first takes the imports
and torch's first calls out of the timing. Not a test: run it and copy the figures into
docs/performance.md. RotorPy is a peer, not a dependency: without it this prints how to install
it and exits 0.

    .venv/bin/python bench/bench_rotorpy.py [--seconds 0.25] [--sizes 1 100 10000]
        [--integrator dopri5|rk4] [--threads 1]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from importlib import metadata
from typing import Any

DT = 1 / 800  # s, the step of bench/bench_sim.py (vehicle.hummingbird.DT)
HOVER = (0.0, 0.0, 1.0)  # m, the hover point and the start
INSTALL = ".venv/bin/pip install 'rotorpy[batched]'"


def hover_speed(params: dict[str, Any]) -> float:
    """Rotor speed, rad/s, at which the four rotors carry the vehicle's weight."""
    return math.sqrt(params["mass"] * 9.81 / 4 / params["k_eta"])


def single(seconds: float) -> tuple[int, float]:
    """(steps, wall seconds) of ``rotorpy.simulate.simulate`` flying one vehicle ``seconds``."""
    import numpy as np
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.estimators.nullestimator import NullEstimator
    from rotorpy.sensors.external_mocap import MotionCapture
    from rotorpy.sensors.imu import Imu
    from rotorpy.simulate import simulate
    from rotorpy.trajectories.hover_traj import HoverTraj
    from rotorpy.vehicles.hummingbird_params import quad_params
    from rotorpy.vehicles.multirotor import Multirotor
    from rotorpy.wind.default_winds import NoWind
    from rotorpy.world import World

    x0 = {
        "x": np.array(HOVER),
        "v": np.zeros(3),
        "q": np.array([0.0, 0.0, 0.0, 1.0]),
        "w": np.zeros(3),
        "wind": np.zeros(3),
        "rotor_speeds": np.full(4, hover_speed(quad_params)),
    }
    rate = round(1 / DT)
    noise = {  # rotorpy.environments.Environment's default motion capture
        "pos_noise_density": 0.0005 * np.ones(3),
        "vel_noise_density": 0.0010 * np.ones(3),
        "att_noise_density": 0.0005 * np.ones(3),
        "rate_noise_density": 0.0005 * np.ones(3),
        "vel_artifact_max": 5,
        "vel_artifact_prob": 0.001,
        "rate_artifact_max": 1,
        "rate_artifact_prob": 0.0002,
    }
    parts = (
        World.empty((-3, 3, -3, 3, -3, 3)),
        x0,
        Multirotor(quad_params, initial_state=x0),
        SE3Control(quad_params),
        HoverTraj(x0=np.array(HOVER)),
        NoWind(),
        Imu(sampling_rate=rate),
        MotionCapture(sampling_rate=rate, mocap_params=noise, with_artifacts=False),
        NullEstimator(),
    )
    t0 = time.perf_counter()
    out = simulate(*parts, seconds, DT, 0.25, use_mocap=False, terminate=False)
    wall = time.perf_counter() - t0
    return len(out[0]) - 1, wall


def batched(m: int, seconds: float, integrator: str) -> tuple[int, float]:
    """(vehicle-steps, wall seconds) of ``simulate_batch`` flying ``m`` vehicles ``seconds``."""
    import numpy as np
    import torch
    from rotorpy.controllers.quadrotor_control import BatchedSE3Control
    from rotorpy.sensors.imu import BatchedImu
    from rotorpy.simulate import simulate_batch
    from rotorpy.trajectories.hover_traj import BatchedHoverTraj
    from rotorpy.vehicles.hummingbird_params import quad_params
    from rotorpy.vehicles.multirotor import BatchedMultirotor, BatchedMultirotorParams
    from rotorpy.wind.default_winds import BatchedNoWind
    from rotorpy.world import World

    cpu = torch.device("cpu")
    params = BatchedMultirotorParams([quad_params] * m, m, cpu)
    x0 = {
        "x": torch.tensor(HOVER).repeat(m, 1).double(),
        "v": torch.zeros(m, 3).double(),
        "q": torch.tensor([0.0, 0.0, 0.0, 1.0]).repeat(m, 1).double(),
        "w": torch.zeros(m, 3).double(),
        "wind": torch.zeros(m, 3).double(),
        "rotor_speeds": torch.full((m, 4), hover_speed(quad_params)).double(),
    }
    parts = (
        World.empty((-3, 3, -3, 3, -3, 3)),
        x0,
        BatchedMultirotor(params, m, x0, cpu, integrator=integrator),
        BatchedSE3Control(params, m, cpu),
        BatchedHoverTraj(m, x0=np.tile(HOVER, (m, 1))),
        BatchedNoWind(m),
        BatchedImu(m, sampling_rate=round(1 / DT)),
    )
    t0 = time.perf_counter()
    out = simulate_batch(*parts, np.full(m, seconds), DT, 0.25, terminate=False)
    wall = time.perf_counter() - t0
    return int(np.sum(out[7])), wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=0.25, help="simulated seconds per size")
    ap.add_argument("--sizes", type=int, nargs="*", default=[1, 100, 10_000])
    ap.add_argument("--integrator", choices=("dopri5", "rk4"), default="dopri5", help="M > 1")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (M > 1)")
    args = ap.parse_args()
    try:
        version = metadata.version("rotorpy")
        import rotorpy.simulate  # noqa: F401
    except (metadata.PackageNotFoundError, ImportError):
        print(f"RotorPy is not installed (a peer, not a dependency): {INSTALL}")
        sys.exit(0)
    try:
        import roma  # noqa: F401
        import torch
        import torchdiffeq  # noqa: F401
    except ImportError:
        torch = None
    else:
        torch.set_num_threads(args.threads)
    print(
        f"rotorpy {version}, cores: {os.cpu_count()}, torch threads: "
        + (
            f"{torch.get_num_threads()} (torch {torch.__version__})"
            if torch
            else "none (no torch, torchdiffeq or roma)"
        )
        + f", dt = 1/{round(1 / DT)} s, {args.seconds:g} simulated s per size"
    )
    print(
        "Hummingbirds hovering at 1 m under RotorPy's SE3 controller, aerodynamics on, no wind, "
        "IMU on, CPU; M = 1 also motion capture; full history kept (the API's)"
    )
    single(0.01)  # first imports and calls outside the timing
    if torch is not None:
        batched(2, 0.01, args.integrator)
    for m in args.sizes:
        if m == 1:
            steps, wall = single(args.seconds)
            how = "simulate, scipy RK45"
        elif torch is None:
            print(f"M = {m:>6}: skipped, the batched simulation needs torch: {INSTALL}")
            continue
        else:
            steps, wall = batched(m, args.seconds, args.integrator)
            how = f"simulate_batch, torchdiffeq {args.integrator}"
        print(
            f"M = {m:>6}: {steps / wall:10.0f} vehicle-steps/s  ({steps / wall / m:8.1f} steps/s"
            f" per vehicle, {steps * DT / wall:8.2f} vehicle-seconds/s; {how}, {wall:.1f} s wall)"
        )


if __name__ == "__main__":
    main()
