"""Learning the systematic errors of Fig. 5 while motion capture is there (the paper's Sec. VI
"learning strategy"): least squares with a prior, in information form, one sample per state
update (10 Hz), in offboard flight only.

Between two updates the firmware sums its accelerometer, its model collective c_model and the
rate offset it took off. At the update, with the offboard estimate (speed, attitude) as truth:

- rotor drag and the lateral accelerometer biases, from a^B_x = -k_d u - q u|u| + b_x and
  a^B_y = -k_d v - q v|v| + b_y (u, v: the body airspeed): parameters (k_d, b_x, b_y);
- the body-z bias and the collective thrust-factor error, from the body-z specific force the
  vertical motion needed, c = (g + z'' - [R (a_x, a_y, 0)]_z) / (cos theta cos phi):
  b_z = a^B_z - c and delta gamma = c / c_model - 1;
- the rate offset per axis, o = b + c_v u (the residual gyro bias and the hub moment of the
  rotor drag that (18) reads as rate, eq. (17)-(18)), from how far the attitude estimate ran from
  the update over the interval: o = o_used - (theta_update - theta_hat) / dt.

A speed term (k_d, c_v) is used only once the data have excited it (``learn_excitation``
samples' worth at 0.5 m/s); until then the assumed value stays: hover alone teaches the biases,
not the drag. Nothing is forgotten: these are constants of the vehicle, kept across flights.
"""

from __future__ import annotations

import math

from vehicle.estimator import R_PHI, R_THETA, _replay_sums
from vehicle.jit import jit
from vehicle.phases import OFFBOARD

PRIOR_SIGMA_KD = 0.3  # 1/s: what is assumed of k_d before any speed
PRIOR_SIGMA_BIAS = 0.1  # m/s^2
PRIOR_SIGMA_OFF = 0.05  # rad/s
PRIOR_SIGMA_OFF_C = 0.05  # rad/s per m/s
PRIOR_SAMPLES_Z = 2.0  # prior weight of the vertical means (samples at 0)
MAX_INTERVAL = 0.5  # s: a longer gap between updates is not one interval


@jit
def accumulate(fw, accel) -> None:
    """Sum this step's samples towards the next update (offboard flight only)."""
    if fw.phase != OFFBOARD:
        fw.ln_n = 0
        fw.ln_t = -math.inf
        return
    for i in range(3):
        fw.ln_acc[i] += accel[i]
    fw.ln_c += fw.c_model
    fw.ln_off[0] += fw.rate_off[0]
    fw.ln_off[1] += fw.rate_off[1]
    fw.ln_n += 1


@jit
def learn(fw, fp, vx, vy, vz, phi, theta, t: float) -> None:
    """One update (the offboard estimate, N steps old) closes an interval: learn from it, before
    (21)-(22) overwrite the estimate it is compared with."""
    n = fw.ln_n
    dti = t - fw.ln_t
    if n > 0 and fw.phase == OFFBOARD and 0.0 < dti <= MAX_INTERVAL:
        _sample(fw, fp, vx, vy, vz, phi, theta, dti, n)
        _solve(fw, fp)
    fw.ln_t = t
    fw.ln_vz = vz
    fw.ln_n = 0
    for i in range(3):
        fw.ln_acc[i] = 0.0
    fw.ln_c = 0.0
    fw.ln_off[0] = 0.0
    fw.ln_off[1] = 0.0


@jit
def _sample(fw, fp, vx, vy, vz, phi, theta, dti: float, n: int) -> None:
    ax, ay, az = fw.ln_acc[0] / n, fw.ln_acc[1] / n, fw.ln_acc[2] / n
    cth, sth, cph, sph = math.cos(theta), math.sin(theta), math.cos(phi), math.sin(phi)
    ub = cth * vx - sth * vz
    vb = sth * sph * vx + cph * vy + cth * sph * vz
    q = fp.drag_quad
    w = 1.0 / (fp.learn_sigma_a * fp.learn_sigma_a)
    # lateral: y = phi . (k_d, b_x, b_y)
    _info3(fw.ln_A, fw.ln_b, -ub, 1.0, 0.0, ax + q * ub * abs(ub), w)
    _info3(fw.ln_A, fw.ln_b, -vb, 0.0, 1.0, ay + q * vb * abs(vb), w)
    # vertical
    # z'' = [R a^B]_z - g: the body-z specific force the vertical motion needed, with the
    # share of the (tilted) lateral drag taken off
    zdd = (vz - fw.ln_vz) / dti
    c_true = (fp.g + zdd + sth * ax - cth * sph * ay) / max(cth * cph, 0.25)
    fw.ln_bz += az - c_true
    fw.ln_dg += c_true / max(fw.ln_c / n, 1.0) - 1.0
    fw.ln_nz += 1
    # rate offsets from the attitude innovation over the interval
    s = _replay_sums(fw, min(fp.update_delay_steps, fw.ring_count))
    wr = 1.0 / (fp.learn_sigma_r * fp.learn_sigma_r)
    yp = fw.ln_off[0] / n - (phi + s[R_PHI] - fw.phi_hat) / dti
    yq = fw.ln_off[1] / n - (theta + s[R_THETA] - fw.theta_hat) / dti
    _info2(fw.ln_rA[0], fw.ln_rb[0], vb, yp, wr)
    _info2(fw.ln_rA[1], fw.ln_rb[1], ub, yq, wr)
    fw.n_learnt += 1


@jit
def _info3(A, b, p0: float, p1: float, p2: float, y: float, w: float) -> None:
    A[0, 0] += w * p0 * p0
    A[0, 1] += w * p0 * p1
    A[0, 2] += w * p0 * p2
    A[1, 1] += w * p1 * p1
    A[1, 2] += w * p1 * p2
    A[2, 2] += w * p2 * p2
    A[1, 0] = A[0, 1]
    A[2, 0] = A[0, 2]
    A[2, 1] = A[1, 2]
    b[0] += w * p0 * y
    b[1] += w * p1 * y
    b[2] += w * p2 * y


@jit
def _info2(A, b, s: float, y: float, w: float) -> None:
    A[0, 0] += w
    A[0, 1] += w * s
    A[1, 1] += w * s * s
    A[1, 0] = A[0, 1]
    b[0] += w * y
    b[1] += w * s * y


@jit
def _solve(fw, fp) -> None:
    """The estimates from the information gathered and the priors."""
    # lateral, (A0 + A) x = A0 x0 + b: Cramer's rule on the 3 x 3
    pk, pb = 1.0 / PRIOR_SIGMA_KD**2, 1.0 / PRIOR_SIGMA_BIAS**2
    a00, a01, a02 = fw.ln_A[0, 0] + pk, fw.ln_A[0, 1], fw.ln_A[0, 2]
    a11, a12, a22 = fw.ln_A[1, 1] + pb, fw.ln_A[1, 2], fw.ln_A[2, 2] + pb
    r0, r1, r2 = fw.ln_b[0] + pk * fp.drag_lin, fw.ln_b[1], fw.ln_b[2]
    det = (
        a00 * (a11 * a22 - a12 * a12)
        - a01 * (a01 * a22 - a12 * a02)
        + a02 * (a01 * a12 - a11 * a02)
    )
    if det > 0.0:
        k = (
            r0 * (a11 * a22 - a12 * a12) - a01 * (r1 * a22 - a12 * r2) + a02 * (r1 * a12 - a11 * r2)
        ) / det
        bx = (
            a00 * (r1 * a22 - a12 * r2) - r0 * (a01 * a22 - a12 * a02) + a02 * (a01 * r2 - r1 * a02)
        ) / det
        by = (
            a00 * (a11 * r2 - r1 * a12) - a01 * (a01 * r2 - r1 * a02) + r0 * (a01 * a12 - a11 * a02)
        ) / det
        fw.kd_hat = max(k, 0.0)
        fw.accel_bias_hat[0] = bx
        fw.accel_bias_hat[1] = by
    excited = fp.learn_excitation * 0.25 / (fp.learn_sigma_a * fp.learn_sigma_a)
    fw.kd_ok = fw.ln_A[0, 0] >= excited
    nz = fw.ln_nz + PRIOR_SAMPLES_Z
    fw.accel_bias_hat[2] = fw.ln_bz / nz
    fw.dgamma_hat = fw.ln_dg / nz
    # rate offsets, per axis 2 x 2
    po, pc = 1.0 / PRIOR_SIGMA_OFF**2, 1.0 / PRIOR_SIGMA_OFF_C**2
    for j in range(2):
        A = fw.ln_rA[j]
        m00, m01, m11 = A[0, 0] + po, A[0, 1], A[1, 1] + pc
        d = m00 * m11 - m01 * m01
        if d > 0.0:
            fw.off_hat[j, 0] = (fw.ln_rb[j, 0] * m11 - m01 * fw.ln_rb[j, 1]) / d
            fw.off_hat[j, 1] = (m00 * fw.ln_rb[j, 1] - m01 * fw.ln_rb[j, 0]) / d
    excited_r = fp.learn_excitation * 0.25 / (fp.learn_sigma_r * fp.learn_sigma_r)
    fw.off_ok = fw.ln_rA[0, 1, 1] >= excited_r and fw.ln_rA[1, 1, 1] >= excited_r
