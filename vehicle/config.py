"""A vehicle as a campaign file or ``--model`` describes it: the [vehicle] and [firmware] tables.

Both are msgspec Structs that forbid unknown keys and give every number a range (NaN and infinity
fail the range checks), so a typo or an impossible value is refused with the key's path. Every
[vehicle] error term defaults to zero: without one, a vehicle is the paper's ideal vehicle. The
[firmware] defaults are the paper's.

The live processes take the model on the command line (``--model FILE.toml`` or
``--model key=value``, repeatable); :func:`parse` reads those items against the same Struct.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Literal

import msgspec

from vehicle import hummingbird as hb
from vehicle.estimator import RING


def Range(lo: float, hi: float, *, lo_open: bool = False) -> object:  # used as a type
    """A float in [lo, hi] (or (lo, hi] with lo_open); NaN and infinities fail the check."""
    kw = {"gt": lo} if lo_open else {"ge": lo}
    return Annotated[float, msgspec.Meta(le=hi, **kw)]


NonNeg = Annotated[float, msgspec.Meta(ge=0.0, le=1e3)]
Offset = Annotated[float, msgspec.Meta(ge=-0.2, le=0.2)]
AccelBias = Annotated[float, msgspec.Meta(ge=-2.0, le=2.0)]


class Vehicle(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The error model of the simulated vehicle (vehicle.plant, mocap.model): what the paper's
    controller does not know. All zero = the paper's ideal vehicle."""

    # residual calibration errors, drawn per trial or vehicle (vehicle.errormodel.draw_errors)
    gyro_bias_sigma: Range(0.0, 0.5) = 0.0  # rad/s, std per axis of the uncalibrated gyro bias
    thrust_factor_sigma: Range(0.0, 0.2) = 0.0  # std of gamma_i - 1 per rotor (clipped to +-50 %)
    # the vehicle's own, persistent part of gamma_i - 1 (rotors 1..4): the same in every trial, as
    # when one vehicle is flown N times (the paper's ten runs); each trial's draw scatters around it
    thrust_factor_offset: tuple[Offset, Offset, Offset, Offset] = (0.0, 0.0, 0.0, 0.0)
    # aerodynamics and actuators
    rotor_drag: Range(0.0, 10.0) = 0.0  # 1/s, linear in body-frame airspeed, rotor plane
    rotor_drag_z: Range(0.0, 10.0) = 0.0  # 1/s, linear along body z
    hub_height: Range(-0.5, 0.5) = 0.0  # m, rotor plane above the centre of mass
    frame_drag_xy: Range(0.0, 10.0) = 0.0  # 1/m, quadratic
    frame_drag_z: Range(0.0, 10.0) = 0.0  # 1/m, quadratic
    inflow_gain: Range(0.0, 1.0) = 0.0  # s/m, thrust change per axial airspeed
    motor_tau: Range(0.0, 0.5) = 0.0  # s, first-order motor lag
    # sensors
    gyro_noise: Range(0.0, 0.1) = 0.0  # rad/s/sqrt(Hz), white-noise density
    # accelerometer (the paper firmware ignores it): hb.ACCEL_NOISE_DENSITY, hb.ACCEL_BIAS_RESIDUAL
    accel_noise: Range(0.0, 1.0) = 0.0  # m/s^2/sqrt(Hz), white-noise density per axis
    accel_bias_sigma: Range(0.0, 2.0) = 0.0  # m/s^2, std per axis of the residual bias, per trial
    accel_bias: tuple[AccelBias, AccelBias, AccelBias] = (0.0, 0.0, 0.0)  # m/s^2, the vehicle's own
    mocap_pos_noise: Range(0.0, 0.1) = 0.0  # m, 1 sigma
    mocap_att_noise_deg: Range(0.0, 10.0) = 0.0  # deg, 1 sigma per axis
    # the ground station's drag feed-forward: true = the vehicle's own rotor_drag and
    # frame_drag_xy (an identified vehicle), false = none, [lin 1/s, quad 1/m] = these values
    offboard_drag: bool | tuple[NonNeg, NonNeg] = True

    def feedforward(self) -> tuple[float, float]:
        """(drag_lin, drag_quad) for the offboard controller."""
        if self.offboard_drag is True:
            return self.rotor_drag, self.frame_drag_xy
        if self.offboard_drag is False:
            return 0.0, 0.0
        return float(self.offboard_drag[0]), float(self.offboard_drag[1])


IDEAL_VEHICLE = Vehicle()
"""The paper's vehicle model: no drag, no bias, no noise, no inflow, thrust factors exact."""


PROFILES = ("paper", "aided")
Profile = Literal[PROFILES]


class Aided(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The aided profile (docs/model.md#the-aided-profile): the paper's fail-safe with the
    accelerometer, each part switchable on its own. Its defaults are documented there."""

    lateral_drag: bool = True  # speed and tilt observed through the rotor drag (vehicle.observer)
    thrust_feedback: bool = True  # collective on the measured specific force (vehicle.vertical)
    soft_landing: bool = True  # descend at descent_rate until touchdown (vehicle.landing)
    learning: bool = True  # identify drag, biases, thrust factor, rate offset (vehicle.learner)
    drag: Range(0.0, 10.0, lo_open=True) = hb.ROTOR_DRAG  # 1/s, k_d assumed until identified
    drag_quad: Range(0.0, 10.0) = hb.FRAME_DRAG_XY  # 1/m, frame drag assumed (not identified)
    drag_error: Range(-0.9, 9.0) = 0.0  # k_d used = (1 + this) x identified: robustness studies
    observer_omega: Range(0.0, 20.0, lo_open=True) = 1.0  # rad/s, triple pole of the observer
    k_z: Range(0.0, 100.0) = 9.0  # 1/s^2, height hold in the emergency hover (omega 3, zeta 1)
    k_vz: Range(0.0, 100.0) = 6.0  # 1/s, vertical-speed hold
    k_sf: Range(0.0, 200.0) = 20.0  # 1/s, specific-force loop on the collective
    descent_rate: Range(0.05, 3.0) = 0.5  # m/s, soft landing
    touchdown_accel: Range(0.5, 100.0) = 5.0  # m/s^2, specific-force jump that counts as impact
    touchdown_still: Range(0.05, 5.0) = 0.25  # s without motion after the impact
    landing_margin: Range(0.0, 60.0) = 2.0  # s beyond twice the expected descent: timeout
    zeta: Range(0.0, 10.0, lo_open=True) | None = None  # (24) gains; None: the [firmware] ones
    omega_n: Range(0.0, 50.0, lo_open=True) | None = None


class Firmware(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Onboard parameters (vehicle.firmware FIRMWARE_PARAMS); defaults are the paper's."""

    profile: Profile = "paper"  # "paper": Sec. IV exactly; "aided": with the accelerometer

    zeta: Range(0.0, 10.0, lo_open=True) = hb.ZETA  # damping ratio, eq (24)
    omega_n: Range(0.0, 50.0, lo_open=True) = hb.OMEGA_N  # rad/s, eq (24)
    k_q: Range(0.0, 1000.0, lo_open=True) = hb.K_Q  # 1/s, rate-loop gain, eq (26)
    update_delay_steps: Annotated[int, msgspec.Meta(ge=0, le=RING)] = hb.UPDATE_DELAY_STEPS  # N
    lambda_: Range(0.0, 1.0) = 0.9  # rate-estimator filter parameter, eq (18)
    cmd_timeout: Range(0.0, 10.0, lo_open=True) = 0.05  # s
    hover_time: Range(0.0, 60.0) = hb.EMERGENCY_HOVER_TIME  # s
    crash_accel: Range(0.0, hb.G, lo_open=True) = hb.CRASH_LANDING_ACCEL  # m/s^2
    angle_limit_deg: Range(0.0, 90.0, lo_open=True) = 60.0  # |theta| bound on (24), hb.ANGLE_LIMIT
    gate_max_update_age: Range(0.0, 3600.0, lo_open=True) = hb.GATE_MAX_UPDATE_AGE  # s
    gate_max_angle_deg: Range(0.0, 180.0, lo_open=True) = 60.0  # hb.GATE_MAX_ANGLE, Sec. IV-C
    gate_max_speed: Range(0.0, 100.0, lo_open=True) = hb.GATE_MAX_SPEED  # m/s
    aided: Aided = msgspec.field(default_factory=Aided)  # [firmware.aided], used by "aided" only


def firmware_fields(fw: Firmware, profile: str | None = None) -> dict[str, float]:
    """The [firmware] table as FIRMWARE_PARAMS fields, for the simulator's records and the live
    vehicle process's overrides alike, flown with ``profile`` (default: the table's own)."""
    profile = fw.profile if profile is None else profile
    out = {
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
    if profile == "aided":
        a = fw.aided
        wo = a.observer_omega
        out.update(
            profile=PROFILES.index("aided"),
            lateral_drag=a.lateral_drag,
            thrust_feedback=a.thrust_feedback,
            soft_landing=a.soft_landing,
            learning=a.learning,
            drag_lin=a.drag,
            drag_quad=a.drag_quad,
            drag_error=a.drag_error,
            obs_l1=3.0 * wo,  # (s + wo)^3 = s^3 + L1 s^2 + g L2 s + g L3, vehicle.observer
            obs_l2=3.0 * wo * wo / hb.G,
            obs_l3=wo**3 / hb.G,
            k_z=a.k_z,
            k_vz=a.k_vz,
            k_sf=a.k_sf,
            descent_rate=a.descent_rate,
            touchdown_accel=a.touchdown_accel,
            touchdown_still=a.touchdown_still,
            landing_margin=a.landing_margin,
        )
        if a.zeta is not None:
            out["zeta"] = a.zeta
        if a.omega_n is not None:
            out["omega_n"] = a.omega_n
    return out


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
    """The model as plain data (JSON, a child's argv); ``msgspec.convert(d, Vehicle)`` reads it
    back."""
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
