"""The ground station for one vehicle, as records: estimator + high-level controller + what it
sends (commands at ~60 Hz with the mocap-lost flag, state updates at 10 Hz aged N steps).

Shared by the lockstep simulator and the live `arena offboard` process.
"""

from __future__ import annotations

import math

import numpy as np

from arena import estimator as est
from arena.controller import control
from arena.missions import MAX_WAYPOINTS
from vehicle import hummingbird as hb
from vehicle.jit import jit
from vehicle.records import Field, RecordSpec

OFFBOARD_PARAMS = RecordSpec(
    "offboard_params",
    [
        Field("g", hb.G),
        Field("period", 1.0 / 60.0, doc="controller period, s (~60 Hz, Sec. II-C)"),
        Field("update_period", 0.1, doc="state-update period, s (10 Hz, Sec. V-A)"),
        Field("mocap_timeout", 0.02, doc="no frame for this long: mocap lost, s"),
        Field("recovery_frames", 5, "i8", doc="frames after a gap before mocap is trusted"),
        Field("alpha", 0.5, doc="alpha-beta filter position gain"),
        Field("beta", 0.15, doc="alpha-beta filter velocity gain"),
        Field("min_frame_dt", 0.0025, doc="s: frames closer than half the 200 Hz interval"),
        Field("kp", (9.0, 9.0, 12.0), shape=(3,), doc="1/s^2"),
        Field("kd", (5.4, 5.4, 6.0), shape=(3,), doc="1/s"),
        Field("ki", (2.0, 2.0, 4.0), shape=(3,), doc="1/s^3"),
        Field("i_limit", 1.0, doc="integral clamp, m s"),
        Field("drag_lin", 0.0, doc="identified linear drag, 1/s (feed-forward)"),
        Field("drag_quad", 0.0, doc="identified quadratic drag, 1/m (feed-forward)"),
        Field("max_tilt", math.radians(50.0), doc="rad"),
        Field("c_max", 30.0, doc="m/s^2"),
        Field("k_att", 12.0, doc="attitude gain, 1/s"),
        Field("k_yaw", 3.0, doc="yaw gain, 1/s"),
        Field("rate_max", 10.0, doc="rad/s"),
        Field("misalign_phi", 0.0, doc="calibrated marker-frame misalignment, rad"),
        Field("misalign_theta", 0.0),
        Field("stationary_speed", 0.05, doc="m/s: below this for stationary_time, hovering still"),
        Field("stationary_time", 1.0, doc="s"),
        Field("stationary_angle", 2.5e-3, doc="rad: the smoothed attitude may move this much"),
        Field("stationary_tau", 0.2, doc="s: attitude smoothing for the stillness test"),
    ],
)

OFFBOARD_STATE = RecordSpec(
    "offboard_state",
    [
        Field("pos", 0.0, shape=(3,)),
        Field("vel", 0.0, shape=(3,)),
        Field("quat", (1.0, 0.0, 0.0, 0.0), shape=(4,)),
        Field("phi", 0.0),
        Field("theta", 0.0),
        Field("psi", 0.0),
        Field("t_frame", -math.inf, doc="capture time of the last frame"),
        Field("t_frame_rx", -math.inf, doc="arrival time of the last frame, own clock"),
        Field("t_first", 0.0),
        Field("p_first", 0.0, shape=(3,)),
        Field("n_frames", 0, "i8"),
        Field("integral", 0.0, shape=(3,)),
        Field("t_next_ctrl", 0.0),
        Field("t_next_update", 0.0),
        Field("t_still", 0.0, doc="since when the vehicle is still"),
        Field("att_smooth", 0.0, shape=(3,), doc="(phi, theta, psi) low-passed over tau"),
        Field("att_still", 0.0, shape=(3,), doc="att_smooth when the still window began"),
        Field("cmd_seq", 0, "i8"),
        Field("upd_seq", 0, "i8"),
        Field("last_c", 0.0, doc="last commanded c while seeing the vehicle"),
        Field("ref", 0.0, shape=(10,)),
        Field("R", 0.0, shape=(3, 3)),
        Field("Rd", 0.0, shape=(3, 3)),
        Field("E", 0.0, shape=(3, 3)),
    ],
)

MISSION = RecordSpec(
    "mission",
    [
        Field("kind", 0, "i8", doc="arena.missions: HOVER, LINE, CIRCLE, WAYPOINTS"),
        Field("p0", (0.0, 0.0, 1.0), shape=(3,)),
        Field("v", 0.0, shape=(3,)),
        Field("a", 0.0, shape=(2,), doc="CIRCLE: radius, speed; WAYPOINTS: -, speed"),
        Field("yaw", 0.0),
        Field("t_start", 0.0),
        Field("wp", 0.0, shape=(MAX_WAYPOINTS, 3)),
        Field("n_wp", 0, "i8"),
    ],
)


@jit
def still_attitude(os, op, gap: float) -> bool:
    """Sec. V-B calibrates "in hover (as determined by the motion capture system)": the hover is
    still only if the body does not turn either, or the gyro average takes in the true rate of
    the re-trim that follows every bias correction (attitude change / window). True while the
    attitude, low-passed over stationary_tau (the frames' 0.1 deg noise falls to ~0.01 deg),
    stays within stationary_angle of where it was when the still window began."""
    a = 1.0 if not (0.0 <= gap <= op.mocap_timeout) else min(1.0, gap / op.stationary_tau)
    att = (os.phi, os.theta, os.psi)
    still = True
    for i in range(3):
        os.att_smooth[i] += a * _wrap(att[i] - os.att_smooth[i])
        if _beyond(os.att_smooth[i] - os.att_still[i], op.stationary_angle):
            still = False
    return still


@jit
def _wrap(a: float) -> float:
    """An angle difference in (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


WRAP_EXACT = 3.0  # rad: below this |a|, _wrap(a) is a to within 1e-15 rad
WRAP_BAND = 1e-9  # rad: comparisons this close to their limit are made on _wrap itself


@jit
def _beyond(a: float, limit: float) -> bool:
    """|_wrap(a)| > limit. Short of pi, _wrap(a) is a to within 1e-15 rad (sin, cos and atan2
    are each correct to an ulp), so away from the limit the comparison is decided on |a| itself,
    with the same outcome and without the three library calls."""
    d = abs(a)
    if d < WRAP_EXACT and abs(d - limit) > WRAP_BAND:
        return d > limit
    return abs(_wrap(a)) > limit


@jit
def frame_received(os, op, frame, t_capture: float, t_now: float, upd) -> bool:
    """A mocap frame arrived: update the estimate; True (and upd filled) if a state update is due.

    upd = (x, y, z, vx, vy, vz, phi, theta, psi, stationary), velocities in the yawed frame (12).
    The update is formed from this frame, so its age on arrival is the mocap latency plus the data
    channel's: the N of eqs (21)-(22).
    """
    gap = t_capture - os.t_frame
    est.on_frame(os, op, frame, t_capture)
    os.t_frame_rx = t_now
    speed = math.sqrt(os.vel[0] ** 2 + os.vel[1] ** 2 + os.vel[2] ** 2)
    turning = not still_attitude(os, op, gap)  # every frame: it also runs the smoothing
    if turning or speed > op.stationary_speed or not est.mocap_ok(os, op, t_now):
        os.t_still = t_now  # the still window starts again from here
        for i in range(3):
            os.att_still[i] = os.att_smooth[i]
    if t_now < os.t_next_update or not est.mocap_ok(os, op, t_now):
        return False
    os.t_next_update = max(os.t_next_update + op.update_period, t_now)
    c, s = math.cos(os.psi), math.sin(os.psi)
    upd[0] = os.pos[0]
    upd[1] = os.pos[1]
    upd[2] = os.pos[2]
    upd[3] = c * os.vel[0] + s * os.vel[1]  # (12): R3(psi)^T v
    upd[4] = -s * os.vel[0] + c * os.vel[1]
    upd[5] = os.vel[2]
    upd[6] = os.phi
    upd[7] = os.theta
    upd[8] = os.psi
    upd[9] = 1.0 if t_now - os.t_still >= op.stationary_time else 0.0
    os.upd_seq += 1
    return True


@jit(inline="always")
def command_pending(os, t: float) -> bool:
    """The controller's next slot has come: :func:`command_due` would send a command now."""
    return not (t < os.t_next_ctrl)


@jit
def command_due(os, op, ms, t: float, cmd) -> bool:
    """At ~60 Hz: fill cmd = (c, p, q, r, mocap_ok) and return True."""
    if not command_pending(os, t):
        return False
    nxt = os.t_next_ctrl + op.period
    if nxt <= t:  # a stall: this command stands for the missed ones; the next is on its own phase
        nxt += (math.floor((t - nxt) / op.period + 1e-6) + 1.0) * op.period  # 1e-6: a slot at t
    os.t_next_ctrl = nxt
    ok = est.mocap_ok(os, op, t)
    if ok:
        control(os, op, ms, t, cmd)
        os.last_c = cmd[0]
    else:
        # blind: the firmware ignores these and flies on its own estimate; c repeats the last
        # value so that a vehicle resting on the floor is known not to be flying
        cmd[0] = os.last_c
        cmd[1] = 0.0
        cmd[2] = 0.0
        cmd[3] = 0.0
        for i in range(3):
            os.integral[i] = 0.0
    cmd[4] = 1.0 if ok else 0.0
    os.cmd_seq += 1
    return True


def set_feedforward(op, v) -> None:
    """The drag the controller feeds forward (drag_lin, drag_quad) for OFFBOARD_PARAMS records,
    one row or all, from a [vehicle] table (:meth:`vehicle.config.Vehicle.feedforward`)."""
    op["drag_lin"], op["drag_quad"] = v.feedforward()


def new(m: int = 1, **params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(state, params, mission) for M vehicles, missions hovering at 1 m."""
    return OFFBOARD_STATE.new(m), OFFBOARD_PARAMS.new(m, **params), MISSION.new(m)
