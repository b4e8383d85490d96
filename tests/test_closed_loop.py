"""The emergency controller in closed loop on the ideal vehicle (the paper's model: no drag, no
noise, no bias, exact thrust factors, instant motors), Section IV-B.

From a lateral speed v0 at level attitude, (24) with (26) gives the third-order response (27); for
k_q >= 10 |zeta omega_n| it is close to the second-order (25):

    v(t) = v0 exp(-zeta wn t) (cos(wd t) + zeta wn / wd sin(wd t)),  wd = wn sqrt(1 - zeta^2)

(initial conditions v(0) = v0, v'(0) = g theta(0) = 0, v''(0) = g q(0) = 0).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle import hummingbird as hb

ZETA, WN, G = hb.ZETA, hb.OMEGA_N, hb.G
V0 = 1.0  # m/s: small enough that sin/tan ~ theta (peak pitch ~0.1 rad)
T = 2.0  # s, the emergency hover time of Sec. IV-C


def v25(t, v0=V0):
    wd = WN * math.sqrt(1 - ZETA**2)
    return v0 * np.exp(-ZETA * WN * t) * (np.cos(wd * t) + ZETA * WN / wd * np.sin(wd * t))


def v27(t, k_q, v0=V0):
    """(27) in state form x = (v, v', v''), x' = A x, solved by eigen-decomposition."""
    a = np.array(
        [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-k_q * WN**2, -k_q * 2 * ZETA * WN, -k_q]], dtype=float
    )
    lam, vec = np.linalg.eig(a)
    coef = np.linalg.solve(vec, np.array([v0, 0.0, 0.0], dtype=complex))
    return np.real((vec[0] * coef * np.exp(np.outer(t, lam))).sum(axis=1))


@pytest.fixture(scope="module")
def runs(fly_emergency):
    """One batch: k_q = 100 (the paper's), k_q = 10 (below 10 |zeta wn| = 14), speed along x,
    along y, and along x with the vehicle yawed 0.7 rad (speed in both yawed-frame axes)."""
    k_q = np.array([100.0, 10.0, 100.0, 100.0])
    out, fw, *_ = fly_emergency(4, T, v0=(V0, 0.0, 0.0), fw_params={"k_q": k_q})
    out_y, *_ = fly_emergency(1, T, v0=(0.0, -V0, 0.0))
    out_yaw, *_ = fly_emergency(1, T, v0=(V0, 0.0, 0.0), psi=0.7)
    return out, out_y, out_yaw


# Tolerances (m/s, for v0 = 1 m/s): the simulation differs from the continuous (27) by the
# estimator (the (18) correction uses the gyro of the step before, so the rate estimate lags by
# one step: ~1 mrad of pitch during the initial angular acceleration), by g tan(theta) instead of
# g theta (theta^2 / 3 < 0.4 % at 0.1 rad) and by 800 Hz discretisation. Measured: 0.004-0.005.
SIM_VS_27 = 0.008
# The third pole at k_q = 100 moves the response by at most 0.0046 m/s (analytic, below).
SIM_VS_25 = 0.012


def test_third_pole_is_negligible_at_kq_100_analytically():
    t = np.linspace(0.0, T, 2001)
    d100 = np.abs(v27(t, 100.0) - v25(t)).max()
    d10 = np.abs(v27(t, 10.0) - v25(t)).max()
    assert d100 < 0.005 * V0  # 0.46 % of v0
    assert d10 > 8 * d100  # below the 10 |zeta wn| rule the second-order model is poor


def test_speed_follows_25_with_kq_100(runs):
    out, *_ = runs
    t, vx = out["t"], out["vel"][:, 0, 0]
    assert np.abs(vx - v25(t)).max() < SIM_VS_25 * V0
    assert np.abs(vx - v27(t, 100.0)).max() < SIM_VS_27 * V0
    # the response is the paper's: about 4.6 % overshoot (zeta = 0.7) past zero
    assert vx.min() == pytest.approx(v25(t).min(), abs=0.01)
    assert vx.min() < -0.03
    # the lateral speed that was never there stays zero; (30) holds the height
    assert np.abs(out["vel"][:, 0, 1]).max() < 1e-9
    assert np.abs(out["pos"][:, 0, 2] - out["pos"][0, 0, 2]).max() < 0.002  # m


def test_kq_10_deviates_from_25_but_follows_27(runs):
    out, *_ = runs
    t = out["t"]
    err100 = np.abs(out["vel"][:, 0, 0] - v25(t)).max()
    err10 = np.abs(out["vel"][:, 1, 0] - v25(t)).max()
    assert err10 > 4 * err100  # the third pole is what the low gain adds...
    assert err10 > 0.03 * V0
    # ...and (27) accounts for it
    assert np.abs(out["vel"][:, 1, 0] - v27(t, 10.0)).max() < SIM_VS_27 * V0


def test_batch_members_with_the_same_parameters_agree(runs):
    out, *_ = runs
    assert np.array_equal(out["vel"][:, 0], out["vel"][:, 2])
    assert np.array_equal(out["vel"][:, 0], out["vel"][:, 3])


def test_y_axis_analogue(runs):
    """(24) for (v_y, phi, p) has the sign of v_y' = -g phi; a wrong sign would diverge."""
    _, out_y, _ = runs
    t = out_y["t"]
    assert np.abs(out_y["vel"][:, 0, 1] - v25(t, -V0)).max() < SIM_VS_25 * V0
    assert np.abs(out_y["vel"][:, 0, 0]).max() < 1e-9


def test_yawed_vehicle_brakes_along_its_velocity(runs):
    """With yaw 0.7 rad the inertial speed along x is split over both yawed-frame axes (12); each
    axis follows (25), so the inertial velocity keeps its direction and follows (25) too. The
    yaw is held (Sec. IV-B assumes it constant): the estimate integrates psi' = r by (14), the
    truth psi' = (q sin(phi) + r cos(phi)) / cos(theta); with pitch and roll both ~0.07 rad the
    difference integrates to ~2 mrad, so the true yaw is checked to 5 mrad."""
    _, _, out = runs
    t = out["t"]
    assert np.abs(out["vel"][:, 0, 0] - v25(t)).max() < SIM_VS_25 * V0
    assert np.abs(out["vel"][:, 0, 1]).max() < 0.005 * V0
    assert np.abs(out["euler_hat"][:, 0, 0] - 0.7).max() < 1e-4
    assert np.abs(out["euler"][:, 0, 0] - 0.7).max() < 5e-3
