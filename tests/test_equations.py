"""The onboard equations one at a time against hand computation: the rate estimator (17)-(18),
angle and speed propagation (19)-(20), the delayed update (21)-(22), the emergency rate command
(24) with its 60 deg limit, the tilt-compensated thrust (30), the rate loop (26) and the mixer
that inverts (4) and (6).

Tolerances: these are the same floating-point operations in a different order, so agreement is to
rounding (relative 1e-12, absolute 1e-12 on quantities of order 1), unless stated otherwise.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle import firmware
from vehicle import hummingbird as hb
from vehicle.emergency import _limit, collective_thrust, lateral_rate_commands
from vehicle.estimator import RING, propagate
from vehicle.phases import CRASH_LANDING, EMERGENCY_HOVER
from vehicle.rate_loop import mix, rate_loop

RTOL = 1e-12
ATOL = 1e-12


def moments(fp, f):
    """(4): l^B from four rotor thrusts (rotor 1 on +x, 2 on +y, 3 on -x, 4 on -y)."""
    f1, f2, f3, f4 = f
    l, kappa = float(fp["l"]), float(fp["kappa"])
    return np.array([l * (f2 - f4), l * (f3 - f1), kappa * (f1 - f2 + f3 - f4)])


# ---------------------------------------------------------------------------------------------
# (17)-(18)


def test_rate_estimator_one_step_by_hand():
    fw, fp = firmware.new(1, lambda_=0.8)
    rate0 = np.array([0.3, -0.2, 0.05])
    bias = np.array([0.01, -0.03, 0.002])
    fw["rate_hat"] = rate0
    fw["gyro_bias_hat"] = bias
    f = np.array([1.1, 1.3, 1.25, 1.0])  # N, chosen rotor thrusts
    gyro = np.array([0.35, -0.1, 0.04])
    lx, ly, lz = moments(fp[0], f)
    c = f.sum() / float(fp["m_B"][0])  # (6)
    propagate(fw[0], fp[0], lx, ly, lz, c, gyro)

    dt, lam = hb.DT, 0.8
    inertia = np.array([hb.I_XX, hb.I_YY, hb.I_ZZ])
    # (17): predict with the model moment. The paper prints l (f2 - f4) / I_xx for q; by (4) that
    # moment drives p, so each axis uses its own row of (4) and its own inertia.
    pred = rate0 + dt * np.array([lx, ly, lz]) / inertia
    # (18): blend with the bias-compensated gyro of step k
    expect = lam * pred + (1 - lam) * (gyro - bias)
    np.testing.assert_allclose(fw["rate_hat"][0], expect, rtol=RTOL, atol=ATOL)
    # hand numbers for q, so that a wrong row of (4) cannot hide behind the helper above
    q_pred = -0.2 + dt * 0.17 * (1.25 - 1.1) / hb.I_YY
    assert fw["rate_hat"][0][1] == pytest.approx(0.8 * q_pred + 0.2 * (-0.1 + 0.03), rel=RTOL)


def test_rate_estimator_inside_firmware_step_uses_the_mixer_thrusts():
    """Through firmware.step: (17) must predict with the moments of the thrusts actually commanded
    (f_cmd times gamma_hat, by (4)), and (18) must use this step's gyro sample."""
    fw, fp = firmware.new(1, flying=True)
    fw["gamma_hat"] = (1.05, 0.97, 1.02, 0.93)
    fw["rate_hat"] = (0.1, -0.05, 0.02)
    fw["gyro_bias_hat"] = (0.002, 0.001, -0.003)
    assert firmware.receive_command(fw[0], fp[0], 1, 10.5, 0.8, -0.6, 0.3, True, 0.0)
    rate0 = fw["rate_hat"][0].copy()
    gyro = np.array([0.12, -0.07, 0.01])
    firmware.step(fw[0], fp[0], gyro, np.zeros(3), 0.001)
    f = fw["f_cmd"][0] * fw["gamma_hat"][0]
    assert np.all((f > hb.F_MIN) & (f < hb.F_MAX))  # not saturated: the command is followed
    inertia = np.array([hb.I_XX, hb.I_YY, hb.I_ZZ])
    pred = rate0 + hb.DT * moments(fp[0], f) / inertia
    expect = 0.9 * pred + 0.1 * (gyro - fw["gyro_bias_hat"][0])
    np.testing.assert_allclose(fw["rate_hat"][0], expect, rtol=1e-10, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# (19)-(20)


def test_angle_and_speed_propagation_by_hand():
    fw, fp = firmware.new(1)
    phi0, theta0, psi0 = -0.12, 0.2, 0.7
    rate0 = np.array([0.4, -0.3, 0.1])
    v0 = np.array([1.5, -0.5, 0.2])
    p0 = np.array([1.0, 2.0, 1.5])
    fw["phi_hat"], fw["theta_hat"], fw["psi_hat"] = phi0, theta0, psi0
    fw["rate_hat"] = rate0
    fw["v_hat"] = v0
    fw["pos_hat"] = p0
    c = 11.0
    propagate(fw[0], fp[0], 0.0, 0.0, 0.0, c, np.zeros(3))
    dt = hb.DT
    # (19): the angle integrates the step-k rate estimate (not the one (18) just produced)
    assert fw["theta_hat"][0] == pytest.approx(theta0 + rate0[1] * dt, rel=RTOL)
    assert fw["phi_hat"][0] == pytest.approx(phi0 + rate0[0] * dt, rel=RTOL)
    assert fw["psi_hat"][0] == pytest.approx(psi0 + rate0[2] * dt, rel=RTOL)
    # (20) with the step-k angle; y is its analogue from (16): v_y' = -c sin(phi)
    assert fw["v_hat"][0][0] == pytest.approx(v0[0] + c * math.sin(theta0) * dt, rel=RTOL)
    assert fw["v_hat"][0][1] == pytest.approx(v0[1] - c * math.sin(phi0) * dt, rel=RTOL)
    vz = v0[2] + (c * math.cos(theta0) * math.cos(phi0) - hb.G) * dt  # third row of (16)
    assert fw["v_hat"][0][2] == pytest.approx(vz, rel=RTOL)
    # position: the yawed-frame velocity rotated back by R3(psi), (11)-(12)
    cp, sp = math.cos(psi0), math.sin(psi0)
    expect_p = p0 + dt * np.array([cp * v0[0] - sp * v0[1], sp * v0[0] + cp * v0[1], v0[2]])
    np.testing.assert_allclose(fw["pos_hat"][0], expect_p, rtol=RTOL, atol=ATOL)


# ---------------------------------------------------------------------------------------------
# (21)-(22)


@pytest.mark.parametrize("n_steps", [10, 40, 150])  # fewer than N, a few dozen, ring wrapped
def test_delayed_update_replays_the_last_n_increments(n_steps):
    fw, fp = firmware.new(1)
    n = int(fp["update_delay_steps"][0])
    assert n == 21 and RING > n
    rng = np.random.default_rng(n_steps)
    dt = hb.DT
    dq, dp, dvx, dvy = [], [], [], []
    for _ in range(n_steps):
        # record the step-k quantities that (19)-(20) integrate, independently of the ring
        c = 9.81 + rng.normal(0, 1.0)
        dq.append(fw["rate_hat"][0][1] * dt)
        dp.append(fw["rate_hat"][0][0] * dt)
        dvx.append(c * math.sin(fw["theta_hat"][0]) * dt)
        dvy.append(-c * math.sin(fw["phi_hat"][0]) * dt)
        lx, ly, lz = rng.normal(0, 0.05, 3)
        propagate(fw[0], fp[0], lx, ly, lz, c, rng.normal(0, 0.5, 3))
    theta_bar, phi_bar, vx_bar, vy_bar = 0.05, -0.03, 1.2, -0.4
    ok = firmware.receive_update(
        fw[0], fp[0], 1, 0.5, 0.2, 1.0, vx_bar, vy_bar, 0.0, phi_bar, theta_bar, 0.0, False, 1.0
    )
    assert ok
    k = min(n, n_steps)  # before N steps exist, all of them are replayed
    # (21): theta_hat[k|n+1] = theta_bar + sum of the last N q_hat dt
    assert fw["theta_hat"][0] == pytest.approx(theta_bar + sum(dq[-k:]), rel=RTOL, abs=ATOL)
    assert fw["phi_hat"][0] == pytest.approx(phi_bar + sum(dp[-k:]), rel=RTOL, abs=ATOL)
    # (22): v_hat[k|n+1] = v_bar + sum of the last N c sin(theta_hat) dt
    assert fw["v_hat"][0][0] == pytest.approx(vx_bar + sum(dvx[-k:]), rel=RTOL, abs=ATOL)
    assert fw["v_hat"][0][1] == pytest.approx(vy_bar + sum(dvy[-k:]), rel=RTOL, abs=ATOL)
    # and the replay really is N steps: one step more or less would differ measurably
    if n_steps > n:
        assert abs(sum(dq[-k - 1 :]) - sum(dq[-k:])) > 1e-9
        assert abs(sum(dvx[-k - 1 :]) - sum(dvx[-k:])) > 1e-9


def test_update_with_zero_delay_sets_the_estimate():
    fw, fp = firmware.new(1, update_delay_steps=0)
    for _ in range(30):
        propagate(fw[0], fp[0], 0.01, -0.02, 0.0, 10.0, np.array([0.2, -0.1, 0.05]))
    firmware.receive_update(fw[0], fp[0], 1, 1, 2, 3, 0.4, 0.5, 0.6, 0.07, 0.08, 0.09, False, 0)
    assert (fw["theta_hat"][0], fw["phi_hat"][0], fw["psi_hat"][0]) == (0.08, 0.07, 0.09)
    assert tuple(fw["v_hat"][0]) == (0.4, 0.5, 0.6)
    assert tuple(fw["pos_hat"][0]) == (1.0, 2.0, 3.0)


# ---------------------------------------------------------------------------------------------
# (24) and its 60 deg limit


def test_emergency_rate_command_24():
    fw, fp = firmware.new(1)
    theta, phi, vx, vy = 0.1, -0.05, 0.8, -0.6
    fw["theta_hat"], fw["phi_hat"] = theta, phi
    fw["v_hat"] = (vx, vy, 0.1)
    p_c, q_c = lateral_rate_commands(fw[0], fp[0])
    zeta, wn, g = hb.ZETA, hb.OMEGA_N, hb.G
    assert q_c == pytest.approx(-2 * zeta * wn * theta - wn**2 / g * vx, rel=RTOL)  # (24)
    # y analogue: v_y' = -g phi, so the sign of the speed term flips
    assert p_c == pytest.approx(-2 * zeta * wn * phi + wn**2 / g * vy, rel=RTOL)
    # hand numbers: 2 * 0.7 * 2 = 2.8, 4 / 9.81
    assert q_c == pytest.approx(-0.28 - 0.8 * 4 / 9.81, rel=RTOL)


def test_angle_limit_bounds_the_rate_command():
    fw, fp = firmware.new(1)
    lim = math.radians(60)
    k = float(fp["angle_limit_gain"][0])
    # far from the limit a command passes unchanged
    assert _limit(0.7, 0.2, fp[0]) == 0.7
    assert _limit(-0.7, -0.2, fp[0]) == -0.7
    # close to the limit the rate that would push past it is cut to k (lim - angle)
    a = lim - 0.01
    assert _limit(5.0, a, fp[0]) == pytest.approx(k * 0.01, rel=1e-9)
    assert _limit(-5.0, -a, fp[0]) == pytest.approx(-k * 0.01, rel=1e-9)
    # at or past the limit, only rates that bring it back are allowed
    assert _limit(5.0, lim, fp[0]) == pytest.approx(0.0, abs=1e-12)
    assert _limit(5.0, lim + 0.05, fp[0]) < 0.0
    assert _limit(-5.0, -lim - 0.05, fp[0]) > 0.0
    # and through (24): a huge speed estimate asks for a rate that the limit must cut
    fw["theta_hat"] = lim - 0.001
    fw["v_hat"] = (-40.0, 0.0, 0.0)
    _, q_c = lateral_rate_commands(fw[0], fp[0])
    assert q_c == pytest.approx(k * 0.001, rel=1e-6)


def test_angle_limit_holds_in_closed_loop(fly_emergency):
    """From 9 m/s (inside the 10 m/s gate) with omega_n = 4 rad/s, unlimited (24) would ask for
    q^c = -(wn^2/g) v = -14.7 rad/s and settle the pitch at wn v / (2 zeta g) = 2.6 rad; the
    limit keeps it below 60 deg. (With the default 2 rad/s the speed decays before the pitch
    reaches 50 deg, so the limit would not be exercised.) Tolerance: the estimate approaches the
    limit from below (a first-order approach with gain 10/s integrated at 800 Hz cannot
    overshoot: 1e-9 rad); the true pitch lags the estimate through the rate loop (26) and the
    one-step gyro lag of (18): allow 1 deg."""
    out, fw, *_ = fly_emergency(1, 1.5, v0=(9.0, 0.0, 0.0), fw_params={"omega_n": 4.0})
    theta_hat = out["euler_hat"][:, 0, 1]
    theta = out["euler"][:, 0, 1]
    lim = math.radians(60)
    assert theta_hat.min() >= -lim - 1e-9
    assert theta_hat.min() < -math.radians(59)  # the limit was reached, so it was exercised
    assert np.abs(theta).max() <= lim + math.radians(1.0)
    assert (out["phase"][1:] == EMERGENCY_HOVER).all()  # row 0 is the state before step 0


# ---------------------------------------------------------------------------------------------
# (30) through the mixer


@pytest.mark.parametrize(
    "phase,accel", [(EMERGENCY_HOVER, 0.0), (CRASH_LANDING, hb.CRASH_LANDING_ACCEL)]
)
@pytest.mark.parametrize("theta,phi", [(0.0, 0.0), (0.25, -0.15), (-0.4, 0.3)])
def test_collective_thrust_30_through_the_mixer(phase, accel, theta, phi):
    fw, fp = firmware.new(1, flying=True)
    fw["phase"] = phase
    fw["phase_t0"] = 0.0
    fw["landing_time"] = 100.0
    fw["gamma_hat"] = (1.1, 0.9, 1.05, 0.95)
    fw["theta_hat"], fw["phi_hat"] = theta, phi
    # estimate that makes (24) ask for little rate, so the mixer does not saturate
    fw["v_hat"] = (
        -2 * hb.ZETA * hb.OMEGA_N * theta * hb.G / hb.OMEGA_N**2,
        2 * hb.ZETA * hb.OMEGA_N * phi * hb.G / hb.OMEGA_N**2,
        0.0,
    )
    firmware.step(fw[0], fp[0], np.zeros(3), np.zeros(3), 0.01)
    assert fw["phase"][0] == phase
    f = fw["f_cmd"][0] * fw["gamma_hat"][0]  # what the rotors give if gamma_hat is right
    assert np.all((fw["f_cmd"][0] > hb.F_MIN) & (fw["f_cmd"][0] < hb.F_MAX))
    c = f.sum() / hb.MASS  # (6)
    expect = (hb.G - accel) / (math.cos(theta) * math.cos(phi))  # (30); g - 1 when landing
    assert c == pytest.approx(expect, rel=1e-12)
    assert collective_thrust(fw[0], fp[0], accel) == pytest.approx(expect, rel=1e-12)


def test_hover_thrust_is_at_least_g():
    """Sec. IV-B: c[k] >= g, for any angle estimate."""
    fw, fp = firmware.new(1)
    for theta in np.linspace(-1.0, 1.0, 21):
        for phi in np.linspace(-1.0, 1.0, 21):
            fw["theta_hat"], fw["phi_hat"] = theta, phi
            assert collective_thrust(fw[0], fp[0], 0.0) >= hb.G


# ---------------------------------------------------------------------------------------------
# the mixer inverts (4) and (6); the rate loop realises (26)


def test_mixer_inverts_4_and_6():
    fw, fp = firmware.new(1)
    rng = np.random.default_rng(3)
    for _ in range(200):
        gamma = rng.uniform(0.85, 1.15, 4)
        fw["gamma_hat"] = gamma
        c = rng.uniform(6.0, 20.0)
        lx, ly = rng.uniform(-0.15, 0.15, 2)
        lz = rng.uniform(-0.005, 0.005)
        mix(fw[0], fp[0], c, lx, ly, lz)
        fc = fw["f_cmd"][0]
        assert np.all((fc > hb.F_MIN) & (fc < hb.F_MAX)), "chose a saturating case"
        f = gamma * fc  # Sec. V-B: f_i = gamma_i f_i^c
        np.testing.assert_allclose(moments(fp[0], f), (lx, ly, lz), rtol=1e-10, atol=1e-13)
        assert f.sum() / hb.MASS == pytest.approx(c, rel=1e-12)
        # what the firmware believes it produces is what it asked for
        np.testing.assert_allclose(fw["l_model"][0], (lx, ly, lz), rtol=1e-10, atol=1e-13)
        assert fw["c_model"][0] == pytest.approx(c, rel=1e-12)


def test_mixer_saturation_is_reported_to_the_estimator():
    """A saturated rotor cannot give the moment asked for; l_model must be what the clipped
    thrusts give by (4), or the estimator's prediction (17) would be wrong."""
    fw, fp = firmware.new(1)
    mix(fw[0], fp[0], 30.0, 0.5, 0.0, 0.0)
    f = fw["f_cmd"][0]
    assert f.max() == hb.F_MAX
    np.testing.assert_allclose(fw["l_model"][0], moments(fp[0], f), rtol=1e-12, atol=1e-15)
    assert fw["c_model"][0] == pytest.approx(f.sum() / hb.MASS, rel=1e-12)


def test_rate_loop_26():
    """The moments from the rate loop, put through the rigid body (3), give w' = k (w^c - w_hat)
    (at w = w_hat: the loop feeds back on the estimate)."""
    fw, fp = firmware.new(1)
    rng = np.random.default_rng(5)
    inertia = np.array([hb.I_XX, hb.I_YY, hb.I_ZZ])
    gains = np.array([hb.K_Q, hb.K_Q, float(fp["k_r"][0])])
    for _ in range(50):
        w = rng.uniform(-1.0, 1.0, 3)
        wc = w + rng.uniform(-0.3, 0.3, 3)
        fw["rate_hat"] = w
        rate_loop(fw[0], fp[0], hb.G, *wc)
        lb = fw["l_model"][0]
        wdot = (lb - np.cross(w, inertia * w)) / inertia  # (3)
        np.testing.assert_allclose(wdot, gains * (wc - w), rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# The plant's rotor drag acts at the hubs


@pytest.mark.parametrize("axis", [0, 1])
def test_rotor_drag_at_the_hubs_pitches_the_body_away_from_its_airspeed(axis):
    """Rotor drag is the flapping tilt of the thrust, applied at the rotor plane hub_height above
    the centre of mass: one step of a level vehicle moving at v with equal rotor thrusts gains
    the body rate of that moment alone, h m (k v) / I, turning it to brake (q < 0 when moving
    along +x, p > 0 along +y, by (16)), and none without the lever."""
    from vehicle import plant

    v, k, h, dt = 3.0, hb.ROTOR_DRAG, 0.05, hb.DT
    f = np.full(4, hb.MASS * hb.G / 4)
    rates = []
    for lever in (h, 0.0):
        pp = plant.PLANT_PARAMS.new(1, rotor_drag=k, hub_height=lever)
        ps = plant.hover_state(1, 2.0)
        ps["vel"][0][axis] = v
        plant.step(ps[0], pp[0], f, 0.0, dt)
        rates.append(ps["omega"][0].copy())
    with_lever, without = rates
    inertia = hb.I_YY if axis == 0 else hb.I_XX
    expect = h * hb.MASS * k * v / inertia * dt
    sign = -1.0 if axis == 0 else 1.0
    rate_axis = 1 if axis == 0 else 0
    assert with_lever[rate_axis] == pytest.approx(sign * expect, rel=1e-9)
    np.testing.assert_allclose(without, 0.0, atol=ATOL)
