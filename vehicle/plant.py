"""The plant: a 6-DoF rigid body driven by four rotor thrusts, eqs (1)-(10), plus what the paper
leaves out but a real Hummingbird has (rotor thrust factors and limits, motor lag, rotor and frame
drag, induced inflow), each an explicit parameter whose zero gives the paper's ideal vehicle.

Rotor layout follows eq (4): rotor 1 on +x, 2 on +y, 3 on -x, 4 on -y of the body frame; rotors
1 and 3 turn one way, 2 and 4 the other. The arena is 10 x 10 x 10 m with its floor at z = 0.

The arena's nets hang at |x| = |y| = ``arena_half`` and its ceiling is at ``arena_height``
(``nets``). A vehicle that reaches one is caught there: it stops, its rotors are fouled in the net
and give no thrust whatever the firmware commands, and it falls to the floor below the point where
it was caught. It stays down, rotors fouled, until it is powered on again (:func:`free`, called by
vehicle.host.power_on: someone has taken it out of the net). Without nets (``nets`` False, open
space) crossing the arena's bounds is only recorded (``left_arena``).
"""

from __future__ import annotations

import math

import numpy as np

from vehicle import hummingbird as hb
from vehicle.jit import jit
from vehicle.records import Field, RecordSpec
from vehicle.rng import normal, normal_pair

PLANT_PARAMS = RecordSpec(
    "plant_params",
    [
        Field("m_B", hb.MASS, doc="mass, kg"),
        Field("l", hb.ARM, doc="arm length, m, eq (4)"),
        Field("kappa", hb.KAPPA, doc="yaw moment per thrust, m, eq (4)"),
        Field("I_xx", hb.I_XX),
        Field("I_yy", hb.I_YY),
        Field("I_zz", hb.I_ZZ),
        Field("g", hb.G),
        Field("gamma", 1.0, shape=(4,), doc="true thrust factors: f_i = gamma_i f_i^c, Sec. V-B"),
        Field("f_max", hb.F_MAX, doc="rotor thrust limit, N"),
        Field("motor_tau", 0.0, doc="first-order motor time constant, s (0: instant, the paper)"),
        Field("rotor_drag", 0.0, doc="linear rotor drag, 1/s, in the rotor plane"),
        Field("rotor_drag_z", 0.0, doc="linear drag along body z, 1/s"),
        Field(
            "hub_height", 0.0, doc="rotor plane above the centre of mass, m: lever of rotor drag"
        ),
        Field("frame_drag_xy", 0.0, doc="quadratic frame drag, 1/m"),
        Field("frame_drag_z", 0.0, doc="quadratic frame drag along body z, 1/m"),
        Field("inflow_gain", 0.0, doc="thrust change per axial airspeed, s/m"),
        Field("gyro_bias", 0.0, shape=(3,), doc="constant gyro bias (p, q, r), rad/s"),
        Field("gyro_noise", 0.0, doc="gyro white-noise density, rad/s/sqrt(Hz)"),
        Field("accel_bias", 0.0, shape=(3,), doc="constant accelerometer bias, body axes, m/s^2"),
        Field("accel_noise", 0.0, doc="accelerometer white-noise density, m/s^2/sqrt(Hz)"),
        Field("wind", 0.0, shape=(3,), doc="steady wind, m/s (airspeed = v - wind)"),
        Field(
            "arena_half", 5.0, doc="half-width of the arena, m: its nets hang at |x|, |y| = this"
        ),
        Field("arena_height", 10.0, doc="height of the arena, m: its ceiling"),
        Field(
            "nets", True, "?", doc="the nets and the ceiling catch a vehicle (False: open space)"
        ),
    ],
)

PLANT_STATE = RecordSpec(
    "plant_state",
    [
        Field("pos", 0.0, shape=(3,), doc="x^I, m"),
        Field("vel", 0.0, shape=(3,), doc="dx^I/dt, m/s"),
        Field("quat", 0.0, shape=(4,), doc="R^IB as a unit quaternion (w, x, y, z)"),
        Field("omega", 0.0, shape=(3,), doc="omega^B = (p, q, r), rad/s"),
        Field("f", 0.0, shape=(4,), doc="rotor thrusts now, N"),
        Field("gyro", 0.0, shape=(3,), doc="last gyro output, rad/s"),
        Field(
            "accel", 0.0, shape=(3,), doc="last accelerometer output: specific force, body, m/s^2"
        ),
        Field("on_floor", False, "?"),
        Field("impacted", False, "?", doc="has touched down since the last lift-off"),
        Field("impact_t", math.nan, doc="time of the touchdown since the last lift-off, s"),
        Field("impact_speed", math.nan, doc="|v| at that touchdown, m/s"),
        Field(
            "left_arena", False, "?", doc="reached the nets or the ceiling (open space: crossed)"
        ),
        Field("caught", False, "?", doc="in a net, or fallen from it: no thrust until powered on"),
        Field("caught_t", math.nan, doc="when the vehicle was last caught, s"),
        Field("caught_pos", math.nan, shape=(3,), doc="where it was caught: on the net, m"),
        Field("rng", np.uint64(1), "u8"),
        Field("rng_has_spare", False, "?"),
        Field("rng_spare", 0.0),
        Field("accel_rng", np.uint64(1), "u8", doc="the accelerometer's own noise stream"),
        Field("accel_has_spare", False, "?"),
        Field("accel_spare", 0.0),
    ],
)


def hover_state(m: int, z: float = 1.0) -> np.ndarray:
    """M plants hovering level at height z (rotor thrusts not yet set)."""
    s = PLANT_STATE.new(m)
    s["quat"][:, 0] = 1.0
    s["pos"][:, 2] = z
    return s


@jit
def noise_sigmas(p, dt: float) -> tuple[float, float]:
    """The standard deviations (gyro, accelerometer) of one sample every dt of the sensors' white
    noise densities."""
    return p.gyro_noise / math.sqrt(dt), p.accel_noise / math.sqrt(dt)


@jit
def step(s, p, f_cmd, t: float, dt: float, sigmas=None) -> None:
    """Advance one plant by dt under motor commands f_cmd (4,), eqs (1)-(6), then sample the gyro.

    Semi-implicit Euler for translation and the exact exponential map for attitude: at 800 Hz the
    integration error is far below the model errors studied here. ``sigmas`` is
    :func:`noise_sigmas` of (p, dt) (None: computed here).
    """
    sg, sa = noise_sigmas(p, dt) if sigmas is None else sigmas
    v0 = (s.vel[0], s.vel[1], s.vel[2])  # the accelerometer measures the step's change
    qw, qx, qy, qz = s.quat[0], s.quat[1], s.quat[2], s.quat[3]
    # R^IB from the quaternion: body z axis b3 = R e3, and body x, y axes for drag
    R = _rotation(qw, qx, qy, qz)
    if s.caught:
        _fall_from_net(s, p, t, dt)
        _sample_gyro(s, p, sg)
        _sample_accel(s, p, R, v0, dt, sa)
        return
    r00, r10, r20, r01, r11, r21, r02, r12, r22 = R
    ax_ = s.vel[0] - p.wind[0]
    ay_ = s.vel[1] - p.wind[1]
    az_ = s.vel[2] - p.wind[2]
    # airspeed in the body frame, R^T (v - wind)
    ub = r00 * ax_ + r10 * ay_ + r20 * az_
    vb = r01 * ax_ + r11 * ay_ + r21 * az_
    wb = r02 * ax_ + r12 * ay_ + r22 * az_

    # rotors: f_i = gamma_i f_i^c (Sec. V-B), induced inflow, limits, motor lag
    inflow = 1.0 - p.inflow_gain * wb
    inflow = min(1.5, max(0.5, inflow))
    for i in range(4):
        target = p.gamma[i] * f_cmd[i] * inflow
        target = min(p.f_max * p.gamma[i], max(0.0, target))
        if p.motor_tau > 0.0:
            s.f[i] += (target - s.f[i]) * min(1.0, dt / p.motor_tau)
        else:
            s.f[i] = target
    f1, f2, f3, f4 = s.f[0], s.f[1], s.f[2], s.f[3]
    c = (f1 + f2 + f3 + f4) / p.m_B  # eq (6)
    # eq (4): moments
    lx = p.l * (f2 - f4)
    ly = p.l * (f3 - f1)
    lz = p.kappa * (f1 - f2 + f3 - f4)

    # body-frame drag: linear rotor drag and quadratic frame drag, per unit mass
    dxb = -p.rotor_drag * ub - p.frame_drag_xy * ub * abs(ub)
    dyb = -p.rotor_drag * vb - p.frame_drag_xy * vb * abs(vb)
    dzb = -p.rotor_drag_z * wb - p.frame_drag_z * wb * abs(wb)
    # eq (1): x'' = R c^B + g^I (+ drag rotated to the inertial frame)
    acc_x = r02 * c + r00 * dxb + r01 * dyb + r02 * dzb
    acc_y = r12 * c + r10 * dxb + r11 * dyb + r12 * dzb
    acc_z = r22 * c + r20 * dxb + r21 * dyb + r22 * dzb - p.g

    # Rotor drag is the blade-flapping tilt of each rotor's thrust (Hoffmann et al. 2007): it acts
    # at the hubs, hub_height above the centre of mass, so it also pitches the body away from its
    # airspeed: moment (0, 0, h) x m (dx_rot, dy_rot, 0).
    lx -= p.hub_height * p.m_B * (-p.rotor_drag * vb)
    ly += p.hub_height * p.m_B * (-p.rotor_drag * ub)
    # eq (3): I w' = l - w x I w
    pw, qw_, rw = s.omega[0], s.omega[1], s.omega[2]
    dp = (lx - (qw_ * rw * (p.I_zz - p.I_yy))) / p.I_xx
    dq = (ly - (rw * pw * (p.I_xx - p.I_zz))) / p.I_yy
    dr = (lz - (pw * qw_ * (p.I_yy - p.I_xx))) / p.I_zz

    if s.on_floor:
        # resting on the floor: it leaves only when thrust beats gravity
        if acc_z <= 0.0:
            _rest(s)
            _sample_gyro(s, p, sg)
            _sample_accel(s, p, R, v0, dt, sa)
            return
        s.on_floor = False
        s.impacted = False  # lift-off: the next touchdown is a new impact

    s.vel[0] += acc_x * dt
    s.vel[1] += acc_y * dt
    s.vel[2] += acc_z * dt
    s.pos[0] += s.vel[0] * dt
    s.pos[1] += s.vel[1] * dt
    s.pos[2] += s.vel[2] * dt
    s.omega[0] += dp * dt
    s.omega[1] += dq * dt
    s.omega[2] += dr * dt

    # eq (2) by the exponential map: q <- q (x) exp(omega dt / 2)
    wx, wy, wz = s.omega[0], s.omega[1], s.omega[2]
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    if n > 1e-12:
        h = 0.5 * n * dt
        k = math.sin(h) / n
        dw, dx, dy, dz = math.cos(h), wx * k, wy * k, wz * k
        nw = qw * dw - qx * dx - qy * dy - qz * dz
        nx = qw * dx + qx * dw + qy * dz - qz * dy
        ny = qw * dy - qx * dz + qy * dw + qz * dx
        nz = qw * dz + qx * dy - qy * dx + qz * dw
        inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        s.quat[0] = nw * inv
        s.quat[1] = nx * inv
        s.quat[2] = ny * inv
        s.quat[3] = nz * inv

    if p.nets:
        if (
            abs(s.pos[0]) >= p.arena_half
            or abs(s.pos[1]) >= p.arena_half
            or s.pos[2] >= p.arena_height
        ):
            _catch(s, p, t + dt)
    elif abs(s.pos[0]) > p.arena_half or abs(s.pos[1]) > p.arena_half:
        s.left_arena = True
    if s.pos[2] <= 0.0:
        _floor(s, t, dt)
    _sample_gyro(s, p, sg)
    _sample_accel(s, p, R, v0, dt, sa)


@jit
def _floor(s, t: float, dt: float) -> None:
    """The floor: record the first impact, then the vehicle rests (no bounce)."""
    if not s.impacted:
        s.impacted = True
        s.impact_t = t + dt
        s.impact_speed = math.sqrt(s.vel[0] ** 2 + s.vel[1] ** 2 + s.vel[2] ** 2)
    s.pos[2] = 0.0
    s.on_floor = True
    _rest(s)


@jit
def _catch(s, p, t: float) -> None:
    """A net or the ceiling caught the vehicle at time t: it stops on the net, rotors fouled."""
    s.pos[0] = min(p.arena_half, max(-p.arena_half, s.pos[0]))
    s.pos[1] = min(p.arena_half, max(-p.arena_half, s.pos[1]))
    s.pos[2] = min(p.arena_height, s.pos[2])
    s.caught = True
    s.left_arena = True
    s.caught_t = t
    for i in range(3):
        s.caught_pos[i] = s.pos[i]
    _rest(s)
    for i in range(4):
        s.f[i] = 0.0


@jit
def _fall_from_net(s, p, t: float, dt: float) -> None:
    """Caught: no thrust whatever the firmware commands; it slides down the net to the floor,
    in free fall, and stays there."""
    for i in range(4):
        s.f[i] = 0.0
    if s.on_floor:
        _rest(s)
        return
    s.vel[0] = 0.0
    s.vel[1] = 0.0
    s.vel[2] -= p.g * dt
    s.pos[2] += s.vel[2] * dt
    for i in range(3):
        s.omega[i] = 0.0
    if s.pos[2] <= 0.0:
        _floor(s, t, dt)


FREED_INSIDE = 0.5
"""m inside the nets where a vehicle taken out of a net is put down (:func:`free`)."""


def free(s, p) -> None:
    """Take a caught vehicle (a plant state row) out of the net: put it down on the floor
    FREED_INSIDE m inside every net it lies at, rotors free. The record of the catch is kept."""
    if not s["caught"]:
        return
    half = float(p["arena_half"])
    for j in range(2):
        x = float(s["pos"][j])
        if abs(x) > half - FREED_INSIDE:
            s["pos"][j] = math.copysign(half - FREED_INSIDE, x)
    s["pos"][2] = 0.0
    s["caught"] = False


@jit
def _rest(s) -> None:
    """On the floor: no motion (the padded floor absorbs the impact, no bounce)."""
    for i in range(3):
        s.vel[i] = 0.0
        s.omega[i] = 0.0


@jit
def _rotation(qw: float, qx: float, qy: float, qz: float):
    """The elements (r00, r10, r20, r01, r11, r21, r02, r12, r22) of R^IB for a unit quaternion."""
    return (
        1.0 - 2.0 * (qy * qy + qz * qz),
        2.0 * (qx * qy + qw * qz),
        2.0 * (qx * qz - qw * qy),
        2.0 * (qx * qy - qw * qz),
        1.0 - 2.0 * (qx * qx + qz * qz),
        2.0 * (qy * qz + qw * qx),
        2.0 * (qx * qz + qw * qy),
        2.0 * (qy * qz - qw * qx),
        1.0 - 2.0 * (qx * qx + qy * qy),
    )


@jit
def _sample_accel(s, p, R, v0, dt: float, sigma: float) -> None:
    """Accelerometer output = specific force in the body frame, R^T (x'' - g^I), over this step
    (the change of velocity, so a floor impact shows as the spike it is), plus a constant bias
    and white noise of density accel_noise (its own stream, so the gyro's draws do not move).

    In flight its body-z component is thrust / mass and its x-y components are the rotor drag;
    at rest on the floor it reads g along the vertical; in free fall, zero."""
    sx = (s.vel[0] - v0[0]) / dt
    sy = (s.vel[1] - v0[1]) / dt
    sz = (s.vel[2] - v0[2]) / dt + p.g
    # R^T s with R from the attitude the step started with
    r00, r10, r20, r01, r11, r21, r02, r12, r22 = R
    s.accel[0] = r00 * sx + r10 * sy + r20 * sz + p.accel_bias[0]
    s.accel[1] = r01 * sx + r11 * sy + r21 * sz + p.accel_bias[1]
    s.accel[2] = r02 * sx + r12 * sy + r22 * sz + p.accel_bias[2]
    if p.accel_noise > 0.0:  # three normals a step: a pair and a half, the other half kept
        if s.accel_has_spare:
            z0 = s.accel_spare
            z1, z2, s.accel_rng = normal_pair(s.accel_rng)
            s.accel_has_spare = False
        else:
            z0, z1, s.accel_rng = normal_pair(s.accel_rng)
            z2, s.accel_spare, s.accel_rng = normal_pair(s.accel_rng)
            s.accel_has_spare = True
        s.accel[0] += sigma * z0
        s.accel[1] += sigma * z1
        s.accel[2] += sigma * z2


@jit
def _sample_gyro(s, p, sigma: float) -> None:
    """Gyro output = true rate + constant bias + white noise of density gyro_noise (sigma: its
    standard deviation per sample)."""
    for i in range(3):
        n = normal(s) * sigma if sigma > 0.0 else 0.0
        s.gyro[i] = s.omega[i] + p.gyro_bias[i] + n
