"""The vehicle error model, one mapping for both transports.

A campaign's ``[vehicle]`` table (:class:`arena.campaign.spec.Vehicle`) says what the paper's
controller does not know: drag, hub height, inflow, motor lag, gyro noise, the residual gyro bias
and thrust factors (drawn per trial or per vehicle), mocap noise, and the ground station's drag
feed-forward. The lockstep simulator (arena.campaign.runner.build) and the live processes
(vehicle.process, arena.ground, the live campaign) fill their records with the functions below,
so the two backends cannot drift apart field by field.

The live processes take the model on the command line (``--model FILE.toml`` or
``--model key=value``, repeatable), parsed and validated here by msgspec against the same Struct.
"""

from __future__ import annotations

import math
import re
import zlib
from pathlib import Path

import msgspec
import numpy as np

from arena.campaign.spec import IDEAL_VEHICLE, Firmware, Vehicle

GAMMA_CLIP = (0.5, 1.5)  # a drawn thrust factor is kept physical

__all__ = [
    "firmware_fields",
    "GAMMA_CLIP",
    "IDEAL_VEHICLE",
    "Vehicle",
    "draw_errors",
    "vehicle_seed",
    "set_plant",
    "set_mocap",
    "set_feedforward",
    "parse",
    "is_ideal",
]


def draw_errors(seed: int, v: Vehicle) -> tuple[np.ndarray, np.ndarray]:
    """(gyro bias (3,), thrust factors (4,)) for one trial or vehicle: N(0, sigma) per axis and
    per rotor around the vehicle's persistent thrust_factor_offset, from a numpy Generator seeded
    by ``seed`` (the same draw on either backend)."""
    z = np.random.default_rng(seed).standard_normal(7)
    bias = v.gyro_bias_sigma * z[:3]
    offset = np.asarray(v.thrust_factor_offset, dtype=float)
    gamma = np.clip(1.0 + offset + v.thrust_factor_sigma * z[3:], *GAMMA_CLIP)
    return bias, gamma


def vehicle_seed(seed: int, vid: str) -> int:
    """A 63-bit seed for vehicle ``vid`` of a fleet seeded ``seed``: deterministic across runs and
    hosts (crc32 of the id, not Python's salted hash), independent of how vehicles are packed into
    processes."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(vid.encode())])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def set_plant(pp, v: Vehicle, gyro_bias, gamma) -> None:
    """Fill one PLANT_PARAMS record (vehicle.plant) from the model and its drawn errors."""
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


def set_mocap(mp, v: Vehicle) -> None:
    """Fill one MOCAP_PARAMS record (mocap.model): the measurement noise."""
    mp["pos_noise"] = v.mocap_pos_noise
    mp["att_noise"] = math.radians(v.mocap_att_noise_deg)


def firmware_fields(fw: Firmware) -> dict[str, float]:
    """A campaign's [firmware] as FIRMWARE_PARAMS fields (vehicle.firmware), for both backends:
    the simulator's records and the live vehicle process's overrides."""
    return {
        "zeta": fw.zeta,
        "omega_n": fw.omega_n,
        "k_q": fw.k_q,
        "update_delay_steps": fw.update_delay_steps,
        "lambda_": fw.lambda_,
        "cmd_timeout": fw.cmd_timeout,
        "hover_time": fw.hover_time,
        "crash_accel": fw.crash_accel,
        "angle_limit": math.radians(fw.angle_limit_deg),
        "gate_max_update_age": fw.gate_max_update_age,
        "gate_max_angle": math.radians(fw.gate_max_angle_deg),
        "gate_max_speed": fw.gate_max_speed,
    }


def set_feedforward(op, v: Vehicle) -> None:
    """Fill the drag feed-forward of OFFBOARD_PARAMS (arena.offboard) records: one row or all."""
    op["drag_lin"], op["drag_quad"] = v.feedforward()


def is_ideal(v: Vehicle) -> bool:
    """No plant error at all (the mocap noise and the feed-forward aside)."""
    skip = {"mocap_pos_noise", "mocap_att_noise_deg", "offboard_drag"}
    return all(
        getattr(v, f) == getattr(IDEAL_VEHICLE, f) for f in v.__struct_fields__ if f not in skip
    )


# ------------------------------------------------------------------------------ --model items

_KEY_VALUE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*=(.*)$", re.S)


class ModelError(ValueError):
    """A bad --model item: one line naming the file or the key."""


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _file_table(path: str) -> dict:
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise ModelError(f"--model {path}: no such file (give FILE.toml or key=value)") from None
    except OSError as exc:
        raise ModelError(f"--model {path}: cannot read: {exc.strerror or exc}") from None
    try:
        doc = msgspec.toml.decode(data)
    except msgspec.DecodeError as exc:
        raise ModelError(f"--model {path}: malformed TOML: {_one_line(exc)}") from None
    table = doc.get("vehicle")
    if not isinstance(table, dict):
        raise ModelError(f"--model {path}: no [vehicle] table")
    return table


def _value(key: str, text: str) -> object:
    """A key=value's value as a TOML value (0.4, true, [0.4, 0.01]); a bare word stays a string
    (msgspec then names the key and the type it wanted)."""
    try:
        return msgspec.toml.decode(f"v = {text}")["v"]
    except msgspec.DecodeError:
        return text


def parse(items: list[str] | None, base: Vehicle = IDEAL_VEHICLE) -> Vehicle:
    """The Vehicle of ``--model`` items, in order: a FILE.toml contributes its [vehicle] table
    (a campaign file's other tables are ignored), a key=value sets one key. Unknown keys and bad
    values raise :class:`ModelError` with msgspec's one-line message naming the key."""
    d: dict = msgspec.to_builtins(base)
    for item in items or []:
        m = _KEY_VALUE.match(item)
        if m is None:
            d.update(_file_table(item))
        else:
            d[m.group(1)] = _value(m.group(1), m.group(2).strip())
    try:
        return msgspec.convert(d, Vehicle)
    except msgspec.ValidationError as exc:
        text = _one_line(exc)
        if " - at `$" not in text:
            text += " - at `$`"
        raise ModelError(f"--model: {text.replace('`$', '`vehicle')}") from None


def to_builtins(v: Vehicle) -> dict:
    """The model as plain data (JSON / a child's argv); :func:`parse` of ``key=value`` items or
    ``msgspec.convert(d, Vehicle)`` reads it back."""
    return msgspec.to_builtins(v)


def as_items(v: Vehicle) -> list[str]:
    """``key=value`` items that :func:`parse` turns back into ``v`` (only the non-defaults)."""
    out = []
    for f in v.__struct_fields__:
        val = getattr(v, f)
        if val != getattr(IDEAL_VEHICLE, f):
            if isinstance(val, bool):
                text = "true" if val else "false"
            elif isinstance(val, tuple):
                text = "[" + ", ".join(repr(float(x)) for x in val) + "]"
            else:
                text = repr(float(val))
            out.append(f"{f}={text}")
    return out
