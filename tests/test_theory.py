"""Eq (29): without offboard updates, a constant gyro bias makes the angle error grow linearly,
the speed error quadratically and (by implication) the position error cubically; an initial angle
error with no bias gives a constant angle error, a linear speed error and a quadratic position
error.

The exponents are fitted on log-log axes over 0.1..2 s (the emergency hover time), at 40
logarithmically spaced instants so that each decade weighs the same.

Tolerance on the exponents, +-0.05 n: with e_q constant (29) gives exactly t^n. The rate estimate
(18) reaches the bias with a time constant dt / (1 - lambda) = 12.5 ms, which delays the error by
tau ~ 11 ms: e ~ (t - tau)^n, whose fitted log-log slope over 0.1..2 s is about n (1 + 0.02).
Any other law (t^(n+-1)) is 20-100 % away. The amplitudes are checked against (29) too (3 %: the
same onset delay gives n tau / t = n 0.5 % at 2 s, plus sin(theta) ~ theta), so a wrong bias
compensation or a wrong g cannot pass on the shape alone.
"""

from __future__ import annotations

import numpy as np
import pytest

from vehicle import firmware
from vehicle import hummingbird as hb
from vehicle.estimator import propagate

B = 0.01  # rad/s gyro bias
DELTA = 0.01  # rad initial angle error
G = hb.G
T_FIT = np.geomspace(0.1, 2.0, 40)


def exponent(t, e):
    idx = np.searchsorted(t, T_FIT)
    return np.polyfit(np.log(t[idx]), np.log(np.abs(e[idx])), 1)[0]


def at(t, e, when):
    return e[np.searchsorted(t, when)]


@pytest.fixture(scope="module")
def biased(fly_emergency):
    """Emergency hover on the ideal vehicle from a perfect hover estimate, the true gyro biased
    (vehicle 0 on q, vehicle 1 on p), the firmware's bias estimate zero, no updates."""
    bias = np.array([[0.0, B, 0.0], [B, 0.0, 0.0]])
    out, *_ = fly_emergency(2, 2.0, pp_params={"gyro_bias": bias})
    return out


@pytest.fixture(scope="module")
def misestimated(fly_emergency):
    """The same, unbiased, but the pitch estimate DELTA too high at onset."""
    out, *_ = fly_emergency(1, 2.0, theta_hat_error=DELTA)
    return out


def errors(out, i, att, axis):
    """truth - estimate of the angle (euler column att), yawed-frame speed and position on axis
    (yaw is 0 here, so the yawed frame is the inertial one)."""
    e_ang = out["euler"][:, i, att] - out["euler_hat"][:, i, att]
    e_v = out["vel"][:, i, axis] - out["v_hat"][:, i, axis]
    e_x = out["pos"][:, i, axis] - out["pos_hat"][:, i, axis]
    return e_ang, e_v, e_x


@pytest.mark.parametrize(
    "i,att,axis,sign", [(0, 1, 0, 1.0), (1, 2, 1, -1.0)], ids=["pitch-bias", "roll-bias"]
)
def test_gyro_bias_errors_grow_as_t_t2_t3(biased, i, att, axis, sign):
    t = biased["t"]
    e_ang, e_v, e_x = errors(biased, i, att, axis)
    assert exponent(t, e_ang) == pytest.approx(1.0, abs=0.05)
    assert exponent(t, e_v) == pytest.approx(2.0, abs=0.10)
    assert exponent(t, e_x) == pytest.approx(3.0, abs=0.15)
    # amplitudes of (29) with e_q = -B: e_theta = -B t, e_v = -g B t^2 / 2 (x axis;
    # the y axis has v_y' = -g phi, hence `sign`), e_x = -g B t^3 / 6
    assert at(t, e_ang, 2.0) == pytest.approx(-B * 2.0, rel=0.03)
    assert at(t, e_v, 2.0) == pytest.approx(-sign * G * B * 2.0**2 / 2, rel=0.03)
    assert at(t, e_x, 2.0) == pytest.approx(-sign * G * B * 2.0**3 / 6, rel=0.03)


def test_feedback_drives_the_estimate_not_the_truth(biased):
    """Sec. IV-B after (29): the feedback drives v_hat (and theta_hat) to zero, so the true
    state carries the whole error. The estimate is not exactly zero while the loop settles (the
    rate loop and (18) lag the bias by ~10 ms; |v_hat| peaks at ~2e-4 m/s), which bends the
    truth's log-log slope at 0.1 s, so the truth is checked by amplitude: at 2 s the true speed
    and position are (29)'s error within 3 %, and |v_hat| never exceeds 1 % of |v(2 s)|."""
    t = biased["t"]
    v = biased["vel"][:, 0, 0]
    x = biased["pos"][:, 0, 0] - biased["pos"][0, 0, 0]
    assert at(t, v, 2.0) == pytest.approx(-G * B * 2.0**2 / 2, rel=0.03)
    assert at(t, x, 2.0) == pytest.approx(-G * B * 2.0**3 / 6, rel=0.03)
    assert np.abs(biased["v_hat"][:, 0, 0]).max() < 0.01 * abs(at(t, v, 2.0))
    assert np.abs(biased["euler_hat"][:, 0, 1]).max() < 0.01 * B * 2.0


def test_initial_angle_error_gives_constant_linear_quadratic(misestimated):
    t = misestimated["t"]
    e_ang, e_v, e_x = errors(misestimated, 0, 1, 0)
    # e_theta stays at -DELTA (no bias: e_q = 0), so its exponent is 0
    assert exponent(t, e_ang) == pytest.approx(0.0, abs=0.05)
    assert exponent(t, e_v) == pytest.approx(1.0, abs=0.05)
    assert exponent(t, e_x) == pytest.approx(2.0, abs=0.10)
    # (29) with e_q = 0: e_v = g e_theta(0) t, e_x = g e_theta(0) t^2 / 2
    assert at(t, e_ang, 2.0) == pytest.approx(-DELTA, rel=0.03)
    assert at(t, e_v, 2.0) == pytest.approx(-G * DELTA * 2.0, rel=0.03)
    assert at(t, e_x, 2.0) == pytest.approx(-G * DELTA * 2.0**2 / 2, rel=0.03)


def test_estimator_alone_with_the_vehicle_held_still():
    """The estimator by itself, (17)-(20) with no moments and c = g, fed the gyro of a vehicle
    held level and still (its output is the bias alone): the estimate walks away from the
    truth (zero) as (29) says, and matches the discrete sums of (29) once the (18) filter has
    converged (the filter's onset is summed exactly here: q_hat[k] = B (1 - lambda^k))."""
    fw, fp = firmware.new(1)
    dt, lam = hb.DT, float(fp["lambda_"][0])
    n = int(round(2.0 / dt))
    gyro = np.array([0.0, B, 0.0])
    theta = np.zeros(n + 1)
    v = np.zeros(n + 1)
    x = np.zeros(n + 1)
    for k in range(n):
        propagate(fw[0], fp[0], 0.0, 0.0, 0.0, G, gyro)
        theta[k + 1], v[k + 1], x[k + 1] = (
            fw["theta_hat"][0],
            fw["v_hat"][0][0],
            fw["pos_hat"][0][0],
        )
    t = np.arange(n + 1) * dt
    assert exponent(t, theta) == pytest.approx(1.0, abs=0.05)
    assert exponent(t, v) == pytest.approx(2.0, abs=0.10)
    assert exponent(t, x) == pytest.approx(3.0, abs=0.15)
    # exact discrete recursion: q_hat[k] = B (1 - lam^k), theta[k+1] = theta[k] + q_hat[k] dt,
    # v[k+1] = v[k] + g sin(theta[k]) dt, x[k+1] = x[k] + v[k] dt
    k = np.arange(n)
    q_hat = B * (1 - lam**k)
    th = np.concatenate([[0.0], np.cumsum(q_hat * dt)])
    vv = np.concatenate([[0.0], np.cumsum(G * np.sin(th[:-1]) * dt)])
    xx = np.concatenate([[0.0], np.cumsum(vv[:-1] * dt)])
    np.testing.assert_allclose(theta, th, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(v, vv, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(x, xx, rtol=1e-9, atol=1e-15)
