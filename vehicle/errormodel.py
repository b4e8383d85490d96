"""The vehicle error model's draws, one mapping for both transports.

A [vehicle] table (:class:`vehicle.config.Vehicle`) gives the spread of what the paper's
controller does not know; each trial (simulator) or vehicle (live fleet) draws its own residual
gyro bias and thrust factors from it here, and :func:`set_plant` puts model and draw into a
PLANT_PARAMS record. The lockstep simulator and the live vehicle process call the same functions,
so the two backends cannot drift apart field by field.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from vehicle.config import IDEAL_VEHICLE, Vehicle

GAMMA_CLIP = (0.5, 1.5)  # a drawn thrust factor is kept physical


@dataclass(frozen=True)
class ErrorDraw:
    """One vehicle's draw from its error model: the model and the errors it was drawn with."""

    model: Vehicle = IDEAL_VEHICLE
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rad/s, residual
    gamma: np.ndarray = field(default_factory=lambda: np.ones(4))  # true thrust factors
    accel_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s^2, residual


def draw_errors(seed: int, v: Vehicle) -> tuple[np.ndarray, np.ndarray]:
    """(gyro bias (3,), thrust factors (4,)) for one trial or vehicle: N(0, sigma) per axis and
    per rotor around the vehicle's persistent thrust_factor_offset, from a numpy Generator seeded
    by ``seed`` (the same draw on either backend)."""
    z = np.random.default_rng(seed).standard_normal(7)
    bias = v.gyro_bias_sigma * z[:3]
    offset = np.asarray(v.thrust_factor_offset, dtype=float)
    gamma = np.clip(1.0 + offset + v.thrust_factor_sigma * z[3:], *GAMMA_CLIP)
    return bias, gamma


def draw_accel_bias(seed: int, v: Vehicle) -> np.ndarray:
    """The accelerometer's residual bias (3,) for one trial or vehicle: its own accel_bias plus
    N(0, accel_bias_sigma) per axis, from a stream apart from :func:`draw_errors`' (so adding an
    accelerometer to a model leaves its gyro and thrust-factor draws as they were)."""
    z = np.random.default_rng([seed, 2]).standard_normal(3)
    return np.asarray(v.accel_bias, dtype=float) + v.accel_bias_sigma * z


def vehicle_seed(seed: int, vid: str) -> int:
    """A 63-bit seed for vehicle ``vid`` of a fleet seeded ``seed``: deterministic across runs and
    hosts (crc32 of the id, not Python's salted hash), independent of how vehicles are packed into
    processes."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(vid.encode())])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def draw_fleet(ids: list[str], model: Vehicle = IDEAL_VEHICLE, seed: int = 0) -> list[ErrorDraw]:
    """Per vehicle: the model and its own draw, seeded by (``seed``, vehicle id), so the same
    vehicle gets the same errors whichever process hosts it."""
    out = []
    for vid in ids:
        s = vehicle_seed(seed, vid)
        out.append(ErrorDraw(model, *draw_errors(s, model), draw_accel_bias(s, model)))
    return out


def set_plant(pp, v: Vehicle, gyro_bias, gamma, accel_bias=(0.0, 0.0, 0.0)) -> None:
    """Fill one PLANT_PARAMS record (vehicle.plant) from the model and its drawn errors."""
    pp["accel_noise"] = v.accel_noise
    pp["accel_bias"] = accel_bias
    pp["rotor_drag"] = v.rotor_drag
    pp["rotor_drag_z"] = v.rotor_drag_z
    pp["hub_height"] = v.hub_height
    pp["frame_drag_xy"] = v.frame_drag_xy
    pp["frame_drag_z"] = v.frame_drag_z
    pp["inflow_gain"] = v.inflow_gain
    pp["motor_tau"] = v.motor_tau
    pp["gyro_noise"] = v.gyro_noise
    pp["gyro_bias"] = gyro_bias
    pp["gamma"] = gamma
