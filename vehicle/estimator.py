"""Onboard lateral state estimate, Section IV-A: rates (17)-(18), angles and speeds (19)-(20), and
delayed offboard updates replayed over the last N steps (21)-(22).

The paper derives the x axis (v_x, theta, q); the y axis (v_y, phi, p) is its analogue with
v_y' = -c sin(phi) from (16). Yaw and the vertical channel are integrated the same way so that the
dashboard can draw the onboard estimate; the emergency controller uses psi only to hold it.
Note: (17) as printed uses l (f2 - f4) / I_xx for q; by (4) that moment drives p, so q uses
l (f3 - f1) / I_yy here, the physically consistent reading.
"""

from __future__ import annotations

import math

from vehicle.jit import jit

RING = 64  # capacity of the replay buffer; N = update_delay_steps must not exceed it
# ring columns: increments of phi, theta, psi, v_x, v_y, v_z, x, y, z over one step
R_PHI, R_THETA, R_PSI, R_VX, R_VY, R_VZ, R_X, R_Y, R_Z = range(9)
RING_COLS = 9


@jit
def propagate(fw, fp, lx: float, ly: float, lz: float, c: float, gyro) -> None:
    """One step of (17)-(20) given this step's model moments l^B and collective thrust c."""
    dt = fp.dt
    # (19)-(20): integrate the step-k estimates (the angles read once, so that each one's sine
    # and cosine come from one sincos)
    theta, phi = fw.theta_hat, fw.phi_hat
    d = fw.ring[fw.ring_head]
    d[R_PHI] = fw.rate_hat[0] * dt
    d[R_THETA] = fw.rate_hat[1] * dt
    d[R_PSI] = fw.rate_hat[2] * dt
    d[R_VX] = c * math.sin(theta) * dt  # (20)
    d[R_VY] = -c * math.sin(phi) * dt  # (20), y analogue from (16)
    d[R_VZ] = (c * math.cos(theta) * math.cos(phi) - fp.g) * dt
    integrate(fw, dt)
    if fw.pos_hat[2] < 0.0:  # the floor is known: the estimate does not sink through it
        fw.pos_hat[2] = 0.0
        fw.v_hat[2] = max(fw.v_hat[2], 0.0)

    rates(fw, fp, lx, ly, lz, gyro)


@jit
def integrate(fw, dt: float) -> None:
    """(19)-(20): add the ring row at the head (its angle and speed increments filled in, the
    position increments from the speed estimate here) to the estimate, and move the head on."""
    d = fw.ring[fw.ring_head]
    cps, sps = math.cos(fw.psi_hat), math.sin(fw.psi_hat)
    d[R_X] = (cps * fw.v_hat[0] - sps * fw.v_hat[1]) * dt
    d[R_Y] = (sps * fw.v_hat[0] + cps * fw.v_hat[1]) * dt
    d[R_Z] = fw.v_hat[2] * dt
    fw.phi_hat += d[R_PHI]
    fw.theta_hat += d[R_THETA]  # (19)
    fw.psi_hat += d[R_PSI]
    fw.v_hat[0] += d[R_VX]
    fw.v_hat[1] += d[R_VY]
    fw.v_hat[2] += d[R_VZ]
    fw.pos_hat[0] += d[R_X]
    fw.pos_hat[1] += d[R_Y]
    fw.pos_hat[2] += d[R_Z]
    fw.ring_head = (fw.ring_head + 1) % RING
    if fw.ring_count < RING:
        fw.ring_count += 1


@jit
def rates(fw, fp, lx: float, ly: float, lz: float, gyro) -> None:
    """(17) predict from the model moments, (18) correct with the bias-compensated gyro."""
    dt = fp.dt
    lam = fp.lambda_
    p_minus = fw.rate_hat[0] + dt * lx / fp.I_xx
    q_minus = fw.rate_hat[1] + dt * ly / fp.I_yy
    r_minus = fw.rate_hat[2] + dt * lz / fp.I_zz
    fw.rate_hat[0] = lam * p_minus + (1.0 - lam) * (gyro[0] - fw.gyro_bias_hat[0])
    fw.rate_hat[1] = lam * q_minus + (1.0 - lam) * (gyro[1] - fw.gyro_bias_hat[1])
    fw.rate_hat[2] = lam * r_minus + (1.0 - lam) * (gyro[2] - fw.gyro_bias_hat[2])


@jit
def apply_update(fw, fp, x, y, z, vx, vy, vz, phi, theta, psi) -> None:
    """(21)-(22): the offboard estimate is N steps old; add the increments of those N steps."""
    n = min(fp.update_delay_steps, fw.ring_count)
    s = _replay_sums(fw, n)
    fw.phi_hat = phi + s[R_PHI]
    fw.theta_hat = theta + s[R_THETA]  # (21)
    fw.psi_hat = psi + s[R_PSI]
    fw.v_hat[0] = vx + s[R_VX]  # (22)
    fw.v_hat[1] = vy + s[R_VY]
    fw.v_hat[2] = vz + s[R_VZ]
    fw.pos_hat[0] = x + s[R_X]
    fw.pos_hat[1] = y + s[R_Y]
    fw.pos_hat[2] = z + s[R_Z]


@jit
def _replay_sums(fw, n: int):
    """Sum of each ring column over the newest n steps."""
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = 0.0
    for j in range(n):
        row = fw.ring[(fw.ring_head - 1 - j) % RING]
        s0 += row[0]
        s1 += row[1]
        s2 += row[2]
        s3 += row[3]
        s4 += row[4]
        s5 += row[5]
        s6 += row[6]
        s7 += row[7]
        s8 += row[8]
    return (s0, s1, s2, s3, s4, s5, s6, s7, s8)
