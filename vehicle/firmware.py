"""The onboard firmware: one step per 1.25 ms over explicit state, inputs and time.

Order within step k: the supervisor (Fig. 4) picks the phase; the phase picks (c, p^c, q^c, r^c)
(offboard command, or the emergency controller (24)/(30)); the rate loop (26) and mixer produce the
motor commands; the estimator (17)-(20) propagates with what was commanded. Messages arrive
between steps through :func:`receive_command` and :func:`receive_update`, which validate them and
count what they refuse: a NaN, an infinity, an out-of-range value or a stale sequence number is
never applied.
"""

from __future__ import annotations

import math

import numpy as np

from vehicle import hummingbird as hb
from vehicle import landing, learner, limits, observer, vertical
from vehicle.calibration import accumulate
from vehicle.emergency import collective_thrust, lateral_rate_commands, yaw_rate_command
from vehicle.estimator import RING, RING_COLS, apply_update, propagate
from vehicle.jit import jit
from vehicle.phases import CRASH_LANDING, EMERGENCY_HOVER, IDLE, OFFBOARD, SOFT_LANDING
from vehicle.rate_loop import motors_off, rate_loop
from vehicle.records import Field, RecordSpec
from vehicle.supervisor import TRANSITION_LOG, supervise

PAPER, AIDED = 0, 1  # FIRMWARE_PARAMS.profile: vehicle.config.PROFILES

FIRMWARE_PARAMS = RecordSpec(
    "firmware_params",
    [
        Field("dt", hb.DT, doc="onboard period, s"),
        Field("g", hb.G),
        Field("m_B", hb.MASS, doc="model mass, kg"),
        Field("l", hb.ARM),
        Field("kappa", hb.KAPPA),
        Field("I_xx", hb.I_XX),
        Field("I_yy", hb.I_YY),
        Field("I_zz", hb.I_ZZ),
        Field("f_min", hb.F_MIN),
        Field("f_max", hb.F_MAX),
        Field("k_q", hb.K_Q, doc="rate-loop gain, 1/s, eq (26)"),
        Field("k_r", 20.0, doc="yaw-rate gain, 1/s"),
        Field("lambda_", 0.9, doc="rate-estimator filter parameter, eq (18)"),
        Field("zeta", hb.ZETA, doc="eq (24)"),
        Field("omega_n", hb.OMEGA_N, doc="rad/s, eq (24)"),
        Field("angle_limit", hb.ANGLE_LIMIT, doc="|theta|, |phi| bound on (24), rad"),
        Field("angle_limit_gain", 10.0, doc="1/s, how hard the angle bound pushes back"),
        Field("k_psi", 2.0, doc="yaw-hold gain, 1/s"),
        Field("update_delay_steps", hb.UPDATE_DELAY_STEPS, "i8", doc="N of eqs (21)-(22)"),
        Field("cmd_timeout", 0.05, doc="command-channel timeout, s"),
        Field("hover_time", hb.EMERGENCY_HOVER_TIME, doc="s"),
        Field("crash_accel", hb.CRASH_LANDING_ACCEL, doc="m/s^2"),
        Field("gate_max_update_age", hb.GATE_MAX_UPDATE_AGE, doc="s"),
        Field("gate_max_angle", hb.GATE_MAX_ANGLE, doc="rad"),
        Field("gate_max_speed", hb.GATE_MAX_SPEED, doc="m/s"),
        Field("min_flying_height", 0.1, doc="m: below this last measured height, not flying"),
        Field("bias_cal_time", 2.0, doc="s of gyro averaging, Sec. V-B"),
        Field("auto_calibrate", True, "?", doc="recalibrate in stationary hover"),
        # the aided profile (vehicle.config.Aided; all off: the paper's firmware)
        Field("profile", PAPER, "i8", doc="0 paper, 1 aided (vehicle.config.PROFILES)"),
        Field("lateral_drag", False, "?", doc="observe speed and tilt through the rotor drag"),
        Field("thrust_feedback", False, "?", doc="collective on the measured specific force"),
        Field("soft_landing", False, "?", doc="descend until touchdown instead of a timed fall"),
        Field("learning", False, "?", doc="identify the systematic errors while mocap is there"),
        Field("drag_lin", hb.ROTOR_DRAG, doc="k_d assumed until identified, 1/s"),
        Field("drag_quad", hb.FRAME_DRAG_XY, doc="frame drag assumed, 1/m"),
        Field("drag_error", 0.0, doc="k_d used = (1 + this) x identified"),
        Field("obs_l1", 3.0, doc="observer gain on the speed, 1/s (triple pole at 1 rad/s)"),
        Field("obs_l2", 3.0 / hb.G, doc="observer gain on the tilt, rad/m"),
        Field("obs_l3", 1.0 / hb.G, doc="observer gain on the rate offset, rad/(m s)"),
        Field("obs_after", 0.15, doc="s without an update before the observer corrects"),
        Field("k_z", 9.0, doc="height hold, 1/s^2"),
        Field("k_vz", 6.0, doc="vertical-speed hold, 1/s"),
        Field("k_sf", 20.0, doc="specific-force loop, 1/s"),
        Field("descent_rate", 0.5, doc="soft-landing descent, m/s"),
        Field("touchdown_accel", 5.0, doc="specific-force jump that counts as an impact, m/s^2"),
        Field("touchdown_still", 0.25, doc="s without motion after the impact"),
        Field("landing_margin", 2.0, doc="s beyond twice the expected descent: timeout"),
        Field("learn_sigma_a", 0.05, doc="1 sigma of one 0.1 s accelerometer sample, m/s^2"),
        Field("learn_sigma_r", 0.03, doc="1 sigma of one rate-offset sample, rad/s"),
        Field("learn_excitation", 10.0, doc="samples at 0.5 m/s before a speed term is used"),
    ],
)

FIRMWARE_STATE = RecordSpec(
    "firmware_state",
    [
        Field("phase", IDLE, "i8"),
        Field("reason", 0, "i8"),
        Field("phase_t0", 0.0),
        Field("landing_time", 0.0, doc="crash-landing duration, s"),
        Field("psi_hold", 0.0),
        # estimate
        Field("rate_hat", 0.0, shape=(3,), doc="(p, q, r) estimate, (17)-(18)"),
        Field("phi_hat", 0.0),
        Field("theta_hat", 0.0),
        Field("psi_hat", 0.0),
        Field("v_hat", 0.0, shape=(3,), doc="yawed-frame velocity estimate, (20)"),
        Field("pos_hat", 0.0, shape=(3,)),
        Field("gyro_bias_hat", 0.0, shape=(3,), doc="q_hat_0 of (18)"),
        Field("gamma_hat", 1.0, shape=(4,), doc="calibrated thrust factors"),
        Field("ring", 0.0, shape=(RING, RING_COLS), doc="last steps' increments, (21)-(22)"),
        Field("ring_head", 0, "i8"),
        Field("ring_count", 0, "i8"),
        # inputs
        Field("cmd_seq", -1, "i8"),
        Field("cmd_c", 0.0),
        Field("cmd_p", 0.0),
        Field("cmd_q", 0.0),
        Field("cmd_r", 0.0),
        Field("cmd_mocap_ok", False, "?"),
        Field("t_cmd", -math.inf, doc="time the last command was accepted"),
        Field("upd_seq", -1, "i8"),
        Field("t_update", -math.inf),
        Field("z_meas", 0.0, doc="last measured height, m (from updates)"),
        Field("stationary", False, "?"),
        Field("rejected_cmd", 0, "i8"),
        Field("rejected_update", 0, "i8"),
        Field("stale_cmd", 0, "i8"),
        Field("stale_update", 0, "i8"),
        Field("lease", 0, "i8", doc="the owner's lease its radio accepts (vehicle.host)"),
        Field("foreign", 0, "i8", doc="commands and updates refused: not the owner's lease"),
        # outputs
        Field("f_cmd", 0.0, shape=(4,), doc="motor thrust commands, N"),
        Field("c_model", 0.0, doc="collective thrust the firmware believes it commands"),
        Field("l_model", 0.0, shape=(3,)),
        Field("rate_cmd", 0.0, shape=(3,)),
        Field("transitions", 0.0, shape=(TRANSITION_LOG, 4), doc="(t, from, to, reason)"),
        Field("n_transitions", 0, "i8"),
        # calibration accumulators
        Field("poweron_cal_done", False, "?"),
        Field("cal_t0", 0.0),
        Field("cal_n", 0, "i8"),
        Field("cal_gyro", 0.0, shape=(3,)),
        Field("cal_f", 0.0, shape=(4,)),
        Field("n_calibrations", 0, "i8"),
        # the aided profile: observer, vertical loop, touchdown detector (vehicle.observer,
        # vehicle.vertical, vehicle.landing)
        Field("obs_d", 0.0, shape=(2,), doc="observed rate offset (p, q) beyond the learnt one"),
        Field("rate_off", 0.0, shape=(2,), doc="learnt rate offset (p, q) in use, rad/s"),
        Field("z_ref", 0.0, doc="height held in the emergency hover, m"),
        Field("sf_int", 0.0, doc="specific-force loop integrator, m/s^2"),
        Field("landing_deadline", 0.0, doc="soft landing: timeout, s"),
        Field("td_az", 0.0, doc="low-passed body-z specific force, m/s^2"),
        Field("td_sup", 0.0, doc="low-passed a^B_z - c_model: what the floor carries, m/s^2"),
        Field("td_impact", False, "?"),
        Field("td_t", 0.0, doc="time of the impact"),
        Field("td_still", 0.0, doc="time stillness began"),
        Field("touchdown", False, "?"),
        # the learner (vehicle.learner): information form, and what it has identified
        Field("ln_A", 0.0, shape=(3, 3), doc="information of (k_d, b_x, b_y)"),
        Field("ln_b", 0.0, shape=(3,)),
        Field("ln_rA", 0.0, shape=(2, 2, 2), doc="information of (b, c) per axis p, q"),
        Field("ln_rb", 0.0, shape=(2, 2)),
        Field("ln_nz", 0, "i8", doc="vertical samples"),
        Field("ln_bz", 0.0, doc="sum of body-z bias samples"),
        Field("ln_dg", 0.0, doc="sum of collective thrust-factor samples"),
        Field("ln_acc", 0.0, shape=(3,), doc="accelerometer sum since the last update"),
        Field("ln_c", 0.0, doc="c_model sum since the last update"),
        Field("ln_off", 0.0, shape=(2,), doc="rate_off sum since the last update"),
        Field("ln_n", 0, "i8"),
        Field("ln_t", -math.inf, doc="time of the last update the learner saw"),
        Field("ln_vz", 0.0, doc="its vertical speed"),
        Field("kd_hat", hb.ROTOR_DRAG, doc="identified rotor drag, 1/s"),
        Field("kd_ok", False, "?", doc="enough speed seen for kd_hat to be used"),
        Field("accel_bias_hat", 0.0, shape=(3,), doc="identified accelerometer bias, m/s^2"),
        Field("dgamma_hat", 0.0, doc="identified collective thrust-factor error"),
        Field("off_hat", 0.0, shape=(2, 2), doc="rate offset (b, c) per axis: b + c x speed"),
        Field("off_ok", False, "?", doc="enough speed seen for the c terms to be used"),
        Field("n_learnt", 0, "i8", doc="update intervals the learner used"),
    ],
)

LEARNT = (
    "ln_A", "ln_b", "ln_rA", "ln_rb", "ln_nz", "ln_bz", "ln_dg", "kd_hat", "kd_ok",
    "accel_bias_hat", "dgamma_hat", "off_hat", "off_ok", "n_learnt",
)  # fmt: skip
"""FIRMWARE_STATE fields the learner keeps across flights (a power cycle, a new process)."""

_MAX_C = limits.MAX_THRUST
_MAX_RATE = limits.MAX_RATE
_MAX_SPEED = limits.MAX_SPEED
_MAX_POS = limits.MAX_POSITION
_MAX_ANGLE = limits.MAX_ANGLE


def new(m: int = 1, flying: bool = False, **params) -> tuple[np.ndarray, np.ndarray]:
    """(state, params) for M vehicles. ``flying`` starts them in offboard flight with the power-on
    calibration done (a campaign's vehicles start in the air)."""
    fp = FIRMWARE_PARAMS.new(m, **params)
    fw = FIRMWARE_STATE.new(m)
    if flying:
        fw["phase"] = OFFBOARD
        fw["poweron_cal_done"] = True
    return fw, fp


@jit
def receive_command(
    fw, fp, seq: int, c: float, p: float, q: float, r: float, mocap_ok: bool, t: float
) -> bool:
    """Accept a command if it is finite, in range and newer than the last; else count it."""
    if not (
        0.0 <= c <= _MAX_C and abs(p) <= _MAX_RATE and abs(q) <= _MAX_RATE and abs(r) <= _MAX_RATE
    ):  # NaN fails every comparison, so it lands here too
        fw.rejected_cmd += 1
        return False
    if seq <= fw.cmd_seq:
        fw.stale_cmd += 1
        return False
    fw.cmd_seq = seq
    fw.cmd_c = c
    fw.cmd_p = p
    fw.cmd_q = q
    fw.cmd_r = r
    fw.cmd_mocap_ok = mocap_ok
    fw.t_cmd = t
    return True


@jit
def receive_update(
    fw,
    fp,
    seq: int,
    x: float,
    y: float,
    z: float,
    vx: float,
    vy: float,
    vz: float,
    phi: float,
    theta: float,
    psi: float,
    stationary: bool,
    t: float,
) -> bool:
    """Accept a state update (21)-(22) if finite, in range and newer than the last."""
    if not (
        abs(x) <= _MAX_POS
        and abs(y) <= _MAX_POS
        and abs(z) <= _MAX_POS
        and abs(vx) <= _MAX_SPEED
        and abs(vy) <= _MAX_SPEED
        and abs(vz) <= _MAX_SPEED
        and abs(phi) <= _MAX_ANGLE
        and abs(theta) <= _MAX_ANGLE
        and abs(psi) <= _MAX_ANGLE
    ):
        fw.rejected_update += 1
        return False
    if seq <= fw.upd_seq:
        fw.stale_update += 1
        return False
    fw.upd_seq = seq
    if fp.learning:
        learner.learn(fw, fp, vx, vy, vz, phi, theta, t)
    apply_update(fw, fp, x, y, z, vx, vy, vz, phi, theta, psi)
    fw.t_update = t
    fw.z_meas = z
    fw.stationary = stationary
    return True


@jit
def step(fw, fp, gyro, accel, t: float) -> None:
    """One onboard step at time t with this step's gyro (3,) and accelerometer (3,) samples.

    The paper profile ignores the accelerometer. The aided one keeps the order and differs in
    three places: the learnt and observed rate offsets compensated in the emergency rate
    commands, the collective on the vertical loop (vehicle.vertical), and the accelerometer in
    the estimate (vehicle.observer), with the learner's sums and the touchdown detector after it.
    """
    aided = fp.profile == AIDED
    supervise(fw, fp, t)
    ph = fw.phase
    if ph == OFFBOARD:
        fw.rate_cmd[0] = fw.cmd_p
        fw.rate_cmd[1] = fw.cmd_q
        fw.rate_cmd[2] = fw.cmd_r
        rate_loop(fw, fp, fw.cmd_c, fw.cmd_p, fw.cmd_q, fw.cmd_r)
    elif ph == EMERGENCY_HOVER or ph == CRASH_LANDING or ph == SOFT_LANDING:
        p_c, q_c = lateral_rate_commands(fw, fp)
        if aided:
            # the rate loop holds rate_hat, which runs ahead of the true rate by the offsets
            p_c += fw.rate_off[0] + fw.obs_d[0]
            q_c += fw.rate_off[1] + fw.obs_d[1]
            c = vertical.collective(fw, fp, ph, accel)
        else:
            c = collective_thrust(fw, fp, fp.crash_accel if ph == CRASH_LANDING else 0.0)
        r_c = yaw_rate_command(fw, fp)
        fw.rate_cmd[0] = p_c
        fw.rate_cmd[1] = q_c
        fw.rate_cmd[2] = r_c
        rate_loop(fw, fp, c, p_c, q_c, r_c)
    else:  # IDLE, MOTORS_OFF
        motors_off(fw)
    if aided:
        observer.propagate(fw, fp, fw.l_model[0], fw.l_model[1], fw.l_model[2], gyro, accel, t)
    else:
        propagate(fw, fp, fw.l_model[0], fw.l_model[1], fw.l_model[2], fw.c_model, gyro)
    accumulate(fw, fp, gyro, t)
    if aided:
        if fp.learning:
            learner.accumulate(fw, accel)
        landing.observe(fw, fp, accel, gyro, t)


def transitions(fw_row) -> list[tuple[float, int, int, int]]:
    """The logged transitions of one vehicle, oldest first (at most TRANSITION_LOG)."""
    n = int(fw_row["n_transitions"])
    first = max(0, n - TRANSITION_LOG)
    out = []
    for i in range(first, n):
        t, a, b, r = fw_row["transitions"][i % TRANSITION_LOG]
        out.append((float(t), int(a), int(b), int(r)))
    return out
