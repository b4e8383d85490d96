"""The aided profile's onboard estimate: the paper's dead reckoning (17)-(22) with the
accelerometer in it, and the rotor drag as a speed sensor (Martin & Salaun, ICRA 2010, the
paper's ref. [14]).

On a quadrocopter the accelerometer does not see the tilt: its body x-y components are the rotor
drag, -k_d (u, v) for airspeed (u, v) in the body frame, and its body-z component is the thrust.
So (i) the specific force a^B, rotated by the estimated attitude, replaces the commanded c of
(20): drag, thrust factors and inflow are in the measurement, not missing from the model; and
(ii) inverting the drag gives the body speed, which a third-order observer per axis feeds back
into the speed, the tilt and a rate offset (what the rate estimate (18) credits to a moment that
is not there, e.g. the hub moment of the rotor drag):

    v'     = [R(theta, phi) a^B]_x + L1 e          e = u_drag - u_hat
    theta' = q_hat - o_q - d_q + L2 e              (y axis: v_y' = -g phi, signs mirrored)
    d_q'   = -L3 e

whose error poles are the roots of s^3 + L1 s^2 + g L2 s + g L3 (a triple pole at
``observer_omega``). The learnt rate offset o (vehicle.learner) is taken off before integrating.
Increments go into the same ring as the paper's, so the replay of (21)-(22) is unchanged.
"""

from __future__ import annotations

import math

from vehicle.estimator import R_PHI, R_PSI, R_THETA, R_VX, R_VY, R_VZ, integrate, rates
from vehicle.jit import jit

MIN_DRAG = 0.05  # 1/s: below this the drag tells nothing of the speed, and the observer is off


@jit
def airspeed_from_drag(a: float, k: float, q: float) -> float:
    """The airspeed u whose drag k u + q u |u| is the specific force a (per unit mass)."""
    if q <= 0.0:
        return a / k
    return math.copysign((-k + math.sqrt(k * k + 4.0 * q * abs(a))) / (2.0 * q), a)


@jit
def drag_used(fw, fp) -> float:
    """k_d the observer inverts: the identified one once excited, else the assumed one."""
    k = fw.kd_hat if (fp.learning and fw.kd_ok) else fp.drag_lin
    return max(k * (1.0 + fp.drag_error), 1e-3)


@jit
def propagate(fw, fp, lx: float, ly: float, lz: float, gyro, accel, t: float) -> None:
    """One step of the aided estimate with this step's accelerometer sample a^B (3,)."""
    dt = fp.dt
    ax, ay, az = accel[0], accel[1], accel[2]
    if fp.learning:
        ax -= fw.accel_bias_hat[0]
        ay -= fw.accel_bias_hat[1]
        az -= fw.accel_bias_hat[2]
    cth, sth = math.cos(fw.theta_hat), math.sin(fw.theta_hat)
    cph, sph = math.cos(fw.phi_hat), math.sin(fw.phi_hat)
    vx, vy, vz = fw.v_hat[0], fw.v_hat[1], fw.v_hat[2]
    # eq (1) with R(theta, phi) and the measured specific force in place of (20)'s c
    avx = cth * ax + sth * sph * ay + sth * cph * az
    avy = cph * ay - sph * az
    avz = -sth * ax + cth * sph * ay + cth * cph * az - fp.g
    # body-frame airspeed of the estimate, R^T v
    ub = cth * vx - sth * vz
    vb = sth * sph * vx + cph * vy + cth * sph * vz
    if fp.learning:
        fw.rate_off[0] = fw.off_hat[0, 0] + (fw.off_hat[0, 1] * vb if fw.off_ok else 0.0)
        fw.rate_off[1] = fw.off_hat[1, 0] + (fw.off_hat[1, 1] * ub if fw.off_ok else 0.0)
    rp = fw.rate_hat[0] - fw.rate_off[0] - fw.obs_d[0]
    rq = fw.rate_hat[1] - fw.rate_off[1] - fw.obs_d[1]
    k = drag_used(fw, fp)
    if fp.lateral_drag and t - fw.t_update > fp.obs_after and k >= MIN_DRAG:
        eu = airspeed_from_drag(-ax, k, fp.drag_quad) - ub
        ev = airspeed_from_drag(-ay, k, fp.drag_quad) - vb
        avx += fp.obs_l1 * eu
        avy += fp.obs_l1 * ev
        rq += fp.obs_l2 * eu
        rp -= fp.obs_l2 * ev
        fw.obs_d[1] -= fp.obs_l3 * eu * dt
        fw.obs_d[0] += fp.obs_l3 * ev * dt
    else:
        fw.obs_d[0] = 0.0
        fw.obs_d[1] = 0.0
    d = fw.ring[fw.ring_head]
    d[R_PHI] = rp * dt
    d[R_THETA] = rq * dt
    d[R_PSI] = fw.rate_hat[2] * dt
    d[R_VX] = avx * dt
    d[R_VY] = avy * dt
    d[R_VZ] = avz * dt
    integrate(fw, dt)
    # the floor bounds the height; the speed is measured, so it is not clamped (a touchdown
    # detector must see the descent the height estimate may already have ended)
    fw.pos_hat[2] = max(fw.pos_hat[2], 0.0)
    rates(fw, fp, lx, ly, lz, gyro)
