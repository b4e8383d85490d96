"""K vehicles hosted by one process, as records: what the live vehicle process steps at 800 Hz.

The compiled calls here take whole arrays and an index (a Python call with record views would cost
~10 us instead of ~1) and run the very functions the lockstep simulator runs:
:func:`vehicle.onboard.cycle`, :func:`vehicle.firmware.receive_command` / ``receive_update``.
Time is passed in; processes, sockets and clocks live in the process that hosts them.

Vehicles power on resting on the floor, idle, and calibrate their gyros for 2 s (Sec. V-B). A
``kill`` fault cuts a vehicle's power: the firmware stops and the plant falls with its motors
spinning down; :func:`power_on` brings it back where it lies, with fresh firmware (a vehicle
caught by a net is taken out of it and put down just inside).

A vehicle obeys only its owner: its radio accepts the commands and updates of one lease (the
``lease`` token of FIRMWARE_STATE, :func:`grant`), refuses and counts all others (``foreign``),
and starts with none. The lockstep simulator has a single ground station and no leases (0).
"""

from __future__ import annotations

import math

import numpy as np

from vehicle import firmware, limits, plant
from vehicle import hummingbird as hb
from vehicle.errormodel import ErrorDraw, set_plant
from vehicle.jit import jit
from vehicle.onboard import cycle
from vehicle.records import Field, RecordSpec
from vehicle.rng import seed_state

DT = hb.DT
NO_OWNER = -1  # the lease of a vehicle no one owns: no command is accepted

UPDATE_ROW = RecordSpec(
    "update_row",
    [
        Field("index", 0, "i8", doc="hosted vehicle"),
        Field("lease", 0, "i8"),
        Field("seq", 0, "i8"),
        Field("x"),
        Field("y"),
        Field("z"),
        Field("vx"),
        Field("vy"),
        Field("vz"),
        Field("phi"),
        Field("theta"),
        Field("psi"),
        Field("stationary", False, "?"),
    ],
)
"""One state update as it enters the firmware (the fields of channels.messages.StateUpdate)."""

TELEMETRY_ROW = RecordSpec(
    "telemetry_row",
    [
        Field("phase", 0, "i8"),
        Field("reason", 0, "i8"),
        Field("x", doc="onboard position estimate, m"),
        Field("y"),
        Field("z"),
        Field("vx", doc="onboard velocity estimate, yawed frame, m/s"),
        Field("vy"),
        Field("vz"),
        Field("phi"),
        Field("theta"),
        Field("psi"),
        Field("cmd_age", doc="s since the last accepted command"),
        Field("update_age", doc="s since the last accepted state update"),
        Field("mocap_ok", False, "?"),
        Field("rejected_cmd", 0, "i8"),
        Field("rejected_update", 0, "i8"),
        Field("stale_cmd", 0, "i8"),
        Field("n_transitions", 0, "i8"),
        Field("calibrated", False, "?", doc="the power-on calibration is over"),
        Field("foreign", 0, "i8", doc="commands and updates refused: not the owner's lease"),
    ],
)
"""The numbers of one vehicle's telemetry, read from its firmware record in one compiled call."""

TRUTH_COLS = 10
"""(x, y, z, qw, qx, qy, qz, vx, vy, vz): a row of channels.messages.TruthBatch."""


@jit
def step_hosted(fw, fp, ps, pp, alive, t, upds, n_upd) -> None:
    """State updates in (validated and counted by the firmware), then one onboard cycle per live
    vehicle. Commands do not pass here: :func:`accept_command` latches them on arrival."""
    for j in range(n_upd):
        u = upds[j]
        i = u.index
        if u.lease != fw[i].lease:
            fw[i].foreign += 1
            continue
        firmware.receive_update(
            fw[i], fp[i], u.seq, u.x, u.y, u.z, u.vx, u.vy, u.vz, u.phi, u.theta, u.psi,
            u.stationary, t,
        )  # fmt: skip
    for i in range(fw.shape[0]):
        if alive[i]:
            cycle(fw[i], fp[i], ps[i], pp[i], t)
        else:  # power cut (kill fault): no firmware, the plant falls with f_cmd held at zero
            plant.step(ps[i], pp[i], fw[i].f_cmd, t, fp[i].dt)


@jit
def accept_command(fw, fp, i, lease, seq, c, p, q, r, mocap_ok, t) -> bool:
    """firmware.receive_command for hosted vehicle i, called on a command's arrival, if the
    command belongs to its owner's lease."""
    if lease != fw[i].lease:
        fw[i].foreign += 1
        return False
    return firmware.receive_command(fw[i], fp[i], seq, c, p, q, r, mocap_ok, t)


def grant(fw: np.ndarray, i: int, token: int) -> None:
    """Vehicle i obeys the lease ``token`` from now on, and its sequence numbers start afresh."""
    fw["lease"][i] = token
    fw["cmd_seq"][i] = -1
    fw["upd_seq"][i] = -1


@jit
def pack_telemetry(fw, i, t, out) -> None:
    """The numbers of vehicle i's telemetry into out[0] (a TELEMETRY_ROW)."""
    r = fw[i]
    o = out[0]
    o.phase = r.phase
    o.reason = r.reason
    o.x = r.pos_hat[0]
    o.y = r.pos_hat[1]
    o.z = r.pos_hat[2]
    o.vx = r.v_hat[0]
    o.vy = r.v_hat[1]
    o.vz = r.v_hat[2]
    o.phi = r.phi_hat
    o.theta = r.theta_hat
    o.psi = r.psi_hat
    o.cmd_age = t - r.t_cmd
    o.update_age = t - r.t_update
    o.mocap_ok = r.cmd_mocap_ok
    o.rejected_cmd = r.rejected_cmd
    o.rejected_update = r.rejected_update
    o.stale_cmd = r.stale_cmd
    o.n_transitions = r.n_transitions
    o.calibrated = r.poweron_cal_done
    o.foreign = r.foreign


@jit
def pack_truth(ps, out) -> None:
    """(x, y, z, qw, qx, qy, qz, vx, vy, vz) of every plant into out (K, TRUTH_COLS), speeds
    clamped to what a message may carry."""
    for i in range(ps.shape[0]):
        r = ps[i]
        for j in range(3):
            out[i, j] = r.pos[j]
            out[i, 7 + j] = min(max(r.vel[j], -limits.MAX_SPEED), limits.MAX_SPEED)
        for j in range(4):
            out[i, 3 + j] = r.quat[j]


def new_fleet(
    pads: list[tuple[float, float]],
    seeds: list[int],
    firmware_params: dict | None = None,
    draws: list[ErrorDraw] | None = None,
    **plant_params,
) -> tuple[np.ndarray, ...]:
    """(fw, fp, ps, pp) for K vehicles powered on, resting on their pads, idle.

    ``draws`` (one per vehicle, default the ideal vehicle) fills each PLANT_PARAMS row as the
    simulator does, except the gyro bias, which stays zero until the power-on calibration is over
    (the drawn bias is that calibration's residual). ``seeds`` seed each plant's noise stream."""
    k = len(pads)
    fw, fp = firmware.new(k, **(firmware_params or {}))
    pp = plant.PLANT_PARAMS.new(k, **plant_params)
    for i, d in enumerate(draws or []):
        set_plant(pp[i], d.model, np.zeros(3), d.gamma, d.accel_bias)
    fw["lease"] = NO_OWNER
    ps = plant.hover_state(k, 0.0)
    ps["on_floor"] = True
    for i, ((x, y), seed) in enumerate(zip(pads, seeds, strict=True)):
        ps["pos"][i] = (x, y, 0.0)
        ps["rng"][i] = seed_state(seed & 0x7FFFFFFF, 1)
        ps["accel_rng"][i] = seed_state(seed & 0x7FFFFFFF, 6)
    return fw, fp, ps, pp


def power_off(fw: np.ndarray, i: int) -> None:
    """Cut vehicle i's power: the firmware stops where it is and the motors get no command (the
    plant keeps their lag, so they spin down, and then falls: :func:`step_hosted`)."""
    fw["f_cmd"][i] = 0.0


def power_on(fw: np.ndarray, ps: np.ndarray, pp: np.ndarray, i: int, t: float) -> None:
    """Power vehicle i on again where it lies: on the floor below where it was (if the power came
    back before it landed, it is put down there), level at its heading, at rest, and with fresh
    firmware whose power-on calibration starts now (calibration.accumulate times it from cal_t0).
    Its gyro bias is cleared until that calibration ends, as at the first power-on. A vehicle
    caught by a net has been taken out of it (vehicle.plant.free)."""
    lease = int(fw["lease"][i])
    learnt = {name: np.copy(fw[name][i]) for name in firmware.LEARNT}  # its memory stays
    fresh, _ = firmware.new(1)
    fw[i] = fresh[0]
    for name, value in learnt.items():
        fw[name][i] = value
    fw["lease"][i] = lease  # the radio keeps its pairing
    fw["cal_t0"][i] = t
    r = ps[i]
    plant.free(r, pp[i])
    qw, qx, qy, qz = (float(q) for q in r["quat"])
    psi = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))  # eq (10)
    r["quat"] = (math.cos(0.5 * psi), 0.0, 0.0, math.sin(0.5 * psi))
    r["pos"][2] = 0.0
    r["vel"] = 0.0
    r["omega"] = 0.0
    r["f"] = 0.0
    r["on_floor"] = True
    pp["gyro_bias"][i] = 0.0


def warm_up() -> None:
    """Compile (or load from the cache) every kernel of the host before a clock starts."""
    fw, fp, ps, pp = new_fleet([(0.0, 0.0)], [1])
    upds = UPDATE_ROW.new(1)
    step_hosted(fw, fp, ps, pp, np.ones(1, np.bool_), 0.0, upds, 1)
    accept_command(fw, fp, 0, 0, 0, 0.0, 0.0, 0.0, 0.0, False, 0.0)
    pack_truth(ps, np.zeros((1, TRUTH_COLS)))
    pack_telemetry(fw, 0, 0.0, TELEMETRY_ROW.new(1))
