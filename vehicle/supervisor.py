"""The switching logic of Section IV-C / Fig. 4, as one function over explicit time.

Triggers: the command channel timing out, or commands carrying the "mocap lost" flag. On the first
emergency step the entry gate checks the estimate (last update < 2 s old, angles < 60 deg, speed
< 10 m/s); a bad estimate cuts the motors at once. Otherwise 2 s of emergency hover, then a crash
landing at 1 m/s^2 for sqrt(2 h / a) from the last measured height h, then idle. Whenever the
cause clears (a fresh command without the flag) control returns to the offboard controller.

The aided profile (``soft_landing``) adds a state: after the hover, SOFT_LANDING holds a descent
rate until vehicle.landing detects the touchdown (then IDLE, reason touchdown), or until its
deadline (then IDLE, reason landing_timeout: the motors are cut as the paper's landing ends).

Beyond the paper: a vehicle that was not flying when the fault struck (its last measured height
below ``min_flying_height``) goes idle instead of taking off on its own. Height, not the last
commanded thrust, decides: a ground station may command little thrust for a moment in flight.
"""

from __future__ import annotations

import math

from vehicle import landing
from vehicle.jit import jit
from vehicle.phases import (
    CRASH_LANDING,
    EMERGENCY_HOVER,
    IDLE,
    MOTORS_OFF,
    OFFBOARD,
    R_CAUSE_CLEARED,
    R_CMD_TIMEOUT,
    R_GATE_ANGLE,
    R_GATE_SPEED,
    R_GATE_UPDATE_AGE,
    R_HOVER_ELAPSED,
    R_LANDING_ELAPSED,
    R_LANDING_TIMEOUT,
    R_MOCAP_LOST,
    R_NOT_FLYING,
    R_TOUCHDOWN,
    SOFT_LANDING,
)

TRANSITION_LOG = 32  # transitions kept per vehicle (a ring; n_transitions counts all)


@jit
def supervise(fw, fp, t: float) -> None:
    """Evaluate Fig. 4 at time t and switch phase if a transition fires."""
    fresh = (t - fw.t_cmd) <= fp.cmd_timeout
    cause_clear = fresh and fw.cmd_mocap_ok
    ph = fw.phase
    if ph == OFFBOARD:
        if not fresh:
            _enter_emergency(fw, fp, t, R_CMD_TIMEOUT)
        elif not fw.cmd_mocap_ok:
            _enter_emergency(fw, fp, t, R_MOCAP_LOST)
        return
    if cause_clear:
        transition(fw, t, OFFBOARD, R_CAUSE_CLEARED)
        return
    if ph == EMERGENCY_HOVER and t - fw.phase_t0 >= fp.hover_time and fp.soft_landing:
        landing.start(fw, fp, t)
        transition(fw, t, SOFT_LANDING, R_HOVER_ELAPSED)
    elif ph == SOFT_LANDING:
        if fw.touchdown:
            transition(fw, t, IDLE, R_TOUCHDOWN)
        elif t >= fw.landing_deadline:
            transition(fw, t, IDLE, R_LANDING_TIMEOUT)
    elif ph == EMERGENCY_HOVER and t - fw.phase_t0 >= fp.hover_time:
        h = max(fw.z_meas, 0.0)
        fw.landing_time = math.sqrt(2.0 * h / fp.crash_accel)
        transition(fw, t, CRASH_LANDING, R_HOVER_ELAPSED)
    elif ph == CRASH_LANDING and t - fw.phase_t0 >= fw.landing_time:
        transition(fw, t, IDLE, R_LANDING_ELAPSED)


@jit
def gate(fw, fp, t: float) -> int:
    """The entry gate: 0 if the estimate is good, else the reason it is not."""
    if not (t - fw.t_update < fp.gate_max_update_age):
        return R_GATE_UPDATE_AGE
    if not (abs(fw.theta_hat) < fp.gate_max_angle and abs(fw.phi_hat) < fp.gate_max_angle):
        return R_GATE_ANGLE
    v = math.sqrt(fw.v_hat[0] ** 2 + fw.v_hat[1] ** 2 + fw.v_hat[2] ** 2)
    if not (v < fp.gate_max_speed):
        return R_GATE_SPEED
    return 0


@jit
def _enter_emergency(fw, fp, t: float, cause: int) -> None:
    if fw.z_meas < fp.min_flying_height:
        transition(fw, t, IDLE, R_NOT_FLYING)
        return
    bad = gate(fw, fp, t)
    if bad != 0:
        transition(fw, t, MOTORS_OFF, bad)
        return
    fw.psi_hold = fw.psi_hat
    fw.z_ref = fw.pos_hat[2]  # the aided hover holds the height it was caught at
    fw.sf_int = 0.0
    transition(fw, t, EMERGENCY_HOVER, cause)


@jit
def transition(fw, t: float, dst: int, reason: int) -> None:
    """Switch phase and log (t, from, to, reason)."""
    row = fw.transitions[fw.n_transitions % TRANSITION_LOG]
    row[0] = t
    row[1] = fw.phase
    row[2] = dst
    row[3] = reason
    fw.n_transitions += 1
    fw.phase = dst
    fw.reason = reason
    fw.phase_t0 = t
