"""Calibration, Sec. V-B: the thrust factors of (31), the gyro bias at power-on and in stationary
hover, and the static misalignment of the measurement frame.

The hover calibrations run end to end in the lockstep simulator (arena.sim): the ground station
flags a stationary hover in its updates, the firmware averages gyro and motor commands over 2 s
and solves (31). To look at the firmware between windows the run is continued in 0.25 s chunks
(shorter than a window, so every completed window is seen; test_determinism_sim checks that
chunking does not change the run).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from arena import sim, stages
from vehicle import firmware, onboard, plant
from vehicle import hummingbird as hb
from vehicle.calibration import (
    frame_misalignment,
    gyro_bias,
    thrust_factor_matrix,
    thrust_factors,
)
from vehicle.phases import IDLE, OFFBOARD
from vehicle.rng import seed_state
from vehicle.rotation import quat_to_euler

SIGMA = hb.GYRO_NOISE_DENSITY / math.sqrt(hb.DT)  # rad/s, gyro noise per 800 Hz sample


def run_chunks(b, t_end, chunk=0.25, every=None):
    """Continue the batch to t_end in chunks; call every(b, t) after each chunk."""
    t = float(b.sim["k"][0]) * hb.DT
    while t < t_end - 1e-9:
        t = min(t + chunk, t_end)
        b.gs["stage"] = stages.MISSION  # each chunk ends the fault-free trial at its t_end: go on
        sim.run(b, t)
        if every is not None:
            every(b, t)


def calibrations(b, t_end):
    """Snapshots of (t, gamma_hat, gyro_bias_hat) of each vehicle after each calibration."""
    seen = [[] for _ in range(b.m)]
    last = b.fw["n_calibrations"].copy()

    def look(b, t):
        for i in range(b.m):
            if b.fw["n_calibrations"][i] != last[i]:
                assert b.fw["n_calibrations"][i] == last[i] + 1  # chunk shorter than a window
                last[i] = b.fw["n_calibrations"][i]
                seen[i].append((t, b.fw["gamma_hat"][i].copy(), b.fw["gyro_bias_hat"][i].copy()))

    run_chunks(b, t_end, every=look)
    return seen


# ---------------------------------------------------------------------------------------------
# (31)


def test_closed_form_31_equals_the_linear_solve():
    rng = np.random.default_rng(31)
    for _ in range(200):
        f_c = rng.uniform(0.3, 3.0, 4)
        m = rng.uniform(0.3, 1.0)
        l, kappa, g = rng.uniform(0.1, 0.3), rng.uniform(0.005, 0.05), 9.81
        a = thrust_factor_matrix(f_c, l, kappa, m)
        assert abs(np.linalg.det(a)) > 1e-12
        gamma = np.linalg.solve(a, np.array([0.0, 0.0, 0.0, g]))
        closed = np.array(thrust_factors(*f_c, m, g))
        np.testing.assert_allclose(closed, gamma, rtol=1e-10)
        # and it satisfies (31): zero moments, thrust m g
        np.testing.assert_allclose(a @ closed, [0, 0, 0, g], atol=1e-10)


def test_thrust_factor_matrix_is_31_as_printed():
    f = np.array([1.0, 2.0, 3.0, 4.0])
    l, k, m = 0.2, 0.03, 0.5
    expect = [
        [0, l * 2, 0, -l * 4],
        [-l * 1, 0, l * 3, 0],
        [k * 1, -k * 2, k * 3, -k * 4],
        [1 / m, 2 / m, 3 / m, 4 / m],
    ]
    np.testing.assert_array_equal(thrust_factor_matrix(f, l, k, m), expect)


def test_hover_recovers_the_thrust_factors_end_to_end():
    """Vehicles with worn rotors (gamma_i in 0.9..1.1) hover under offboard control; with
    auto_calibrate on, each stationary window must give gamma_hat = gamma.

    Tolerance 0.3 %: in a stationary hover the rotors give gamma_i f_i^c = m g / (4 cos(tilt))
    with a tilt of a few mrad (1 - cos < 1e-4), and the average over 1600 steps of f^c, which
    jitters with the mocap-noise-driven attitude control, scatters by ~0.03 % (measured <= 0.07
    %). The gammas themselves are up to 10 % off 1, so an uncalibrated or mis-solved factor
    (a swapped rotor, a wrong row of (4)) fails by percents.
    """
    m = 5
    b = sim.new_batch(m + 1, seeds=np.arange(m + 1) + 100)
    gamma = np.random.default_rng(7).uniform(0.9, 1.1, (m + 1, 4))
    b.pp["gamma"] = gamma
    b.pp["gyro_noise"] = hb.GYRO_NOISE_DENSITY
    b.fp["auto_calibrate"] = True
    b.fp["auto_calibrate"][m] = False  # a control: nothing may change without it
    sim.prepare(b)
    seen = calibrations(b, 12.0)
    for i in range(m):
        assert len(seen[i]) >= 2, "the hover was never flagged stationary for 2 s"
        for _, g_hat, _ in seen[i]:
            np.testing.assert_allclose(g_hat, gamma[i], rtol=3e-3)
    # the control vehicle: nothing changed, and its true gamma is far outside the tolerance
    assert seen[m] == [] and np.all(b.fw["gamma_hat"][m] == 1.0)
    assert np.abs(gamma[m] - 1.0).max() > 10 * 3e-3


# ---------------------------------------------------------------------------------------------
# gyro bias


def test_power_on_bias_from_two_seconds_on_the_floor():
    """Idle on the floor for the first 2 s after switch-on: the bias estimate is the mean gyro.

    Tolerance: the mean of n ~ 1600 samples of white noise of sigma = density / sqrt(dt) has
    standard error sigma / sqrt(n) = 6.2e-4 rad/s; allow 4 of them per axis (the run is seeded,
    so this is a fixed draw, not a flaky one). The simulated gyro reads 0 before the plant's first
    step, so one of the n samples lacks the bias: an offset of b / n = 1e-5 rad/s, 2 % of the
    tolerance.
    """
    b = np.array([0.02, -0.035, 0.011])
    fw, fp = firmware.new(1)
    pp = plant.PLANT_PARAMS.new(1, gyro_bias=b, gyro_noise=hb.GYRO_NOISE_DENSITY)
    ps = plant.hover_state(1, 0.0)
    ps["on_floor"] = True
    ps["rng"] = seed_state(5, 1)
    samples = []
    for k in range(int(round(2.5 / hb.DT))):
        if not fw["poweron_cal_done"][0]:
            samples.append(ps["gyro"][0].copy())
        onboard.cycle_all(fw, fp, ps, pp, k * hb.DT)
    samples = np.array(samples)
    n = len(samples)
    assert fw["poweron_cal_done"][0] and fw["n_calibrations"][0] == 1
    assert n == pytest.approx(2.0 / hb.DT, abs=2)
    assert fw["phase"][0] == IDLE and ps["pos"][0][2] == 0.0  # it stayed on the floor
    # the firmware's average is exactly the mean of what it was given ...
    np.testing.assert_allclose(fw["gyro_bias_hat"][0], gyro_bias(samples), rtol=1e-12)
    # ... the noise was really there ...
    assert samples[1:].std(axis=0) == pytest.approx([SIGMA] * 3, rel=0.1)
    # ... and the bias is recovered to what n samples of it allow
    assert np.all(np.abs(fw["gyro_bias_hat"][0] - b) < 4 * SIGMA / math.sqrt(n))


def test_power_on_window_is_abandoned_if_the_vehicle_flies_first():
    """Sec. V-B takes the first two seconds *after switch-on*; a vehicle commanded into flight
    before they are over keeps its prior bias instead of averaging rates of a moving body."""
    fw, fp = firmware.new(1)
    fw["gyro_bias_hat"] = (0.001, 0.002, 0.003)
    for k in range(800):  # 1 s idle
        firmware.step(fw[0], fp[0], np.array([0.5, 0.5, 0.5]), np.zeros(3), k * hb.DT)
    assert not fw["poweron_cal_done"][0]
    assert firmware.receive_command(fw[0], fp[0], 1, hb.G, 0, 0, 0, True, 800 * hb.DT)
    for k in range(800, 4000):
        firmware.step(fw[0], fp[0], np.array([0.5, 0.5, 0.5]), np.zeros(3), k * hb.DT)
        if k % 20 == 0:
            firmware.receive_command(fw[0], fp[0], 2 + k, hb.G, 0, 0, 0, True, (k + 1) * hb.DT)
    assert fw["phase"][0] == OFFBOARD and fw["poweron_cal_done"][0]
    assert tuple(fw["gyro_bias_hat"][0]) == (0.001, 0.002, 0.003)
    assert fw["n_calibrations"][0] == 0


def test_hover_recalibrates_a_gyro_bias():
    """A bias that appeared since power-on (the firmware's estimate is 0) is found again in
    stationary hover, window after window, on six vehicles.

    Tolerance, per window and axis: 2.5e-3 rad/s. The noise alone gives a standard error of
    sigma / sqrt(1600) = 6.2e-4; on top, the true rate's 2 s mean is not zero but the attitude
    change over the window / 2 s. A bias *correction* Delta moves the hover attitude by Delta / k
    (the ground station's attitude loop, k_att = 12 /s, yaw k_yaw = 3 /s): for the yaw axis and
    a 0.015 rad/s correction, 5 mrad, which a window taken during that re-trim would read as a
    2.5e-3 rad/s bias error on its own. The stationary flag therefore also requires the smoothed
    mocap attitude to stay within stationary_angle (2.5 mrad, i.e. at most 1.25e-3 rad/s over a
    2 s window) -- with the re-trim counted (the flag on speed alone) the worst window was off by
    3.5e-3. Systematic error: from the third window on the mean over vehicles and windows must be
    within 6e-4 of b (~4 standard errors of a mean of ~12).
    """
    m = 6
    bias = np.array([0.02, -0.03, 0.015])
    b = sim.new_batch(m, seeds=np.arange(m) + 11)
    b.fp["auto_calibrate"] = True
    b.pp["gyro_bias"] = bias
    b.pp["gyro_noise"] = hb.GYRO_NOISE_DENSITY
    sim.prepare(b)
    seen = calibrations(b, 16.0)
    late = []
    for i in range(m):
        assert len(seen[i]) >= 3
        for j, (_, g_hat, b_hat) in enumerate(seen[i]):
            assert np.all(np.abs(b_hat - bias) < 2.5e-3), (i, j, b_hat - bias)
            np.testing.assert_allclose(g_hat, 1.0, rtol=3e-3)  # the true gamma is 1
            if j >= 2:
                late.append(b_hat - bias)
    assert len(late) >= m
    assert np.all(np.abs(np.mean(late, axis=0)) < 6e-4)


def test_stationary_flag_waits_for_the_attitude_to_settle():
    """Slow but turning is not still (Sec. V-B: a hover "as determined by the motion capture
    system"): a vehicle hovering in place while it yaws at 2 mrad/s -- far below the speed
    threshold -- is never flagged stationary for the 2 s a calibration window needs (a window
    would read 2e-3 rad/s of true rate as bias); the same vehicle not yawing is."""

    def longest_run(flags: list[float]) -> int:
        best = run = 0
        for f in flags:
            run = run + 1 if f == 1.0 else 0
            best = max(best, run)
        return best

    from arena.offboard import OFFBOARD_PARAMS, OFFBOARD_STATE, frame_received
    from vehicle.rotation import euler_to_quat

    flags = {}
    for rate in (0.0, 2e-3):
        op, os = OFFBOARD_PARAMS.new(1), OFFBOARD_STATE.new(1)
        upd = np.zeros(10)
        got = []
        for k in range(int(4.0 / 0.005)):  # 4 s of 200 Hz frames
            t = k * 0.005
            qw, qx, qy, qz = euler_to_quat(rate * t, 0.0, 0.0)
            frame = np.array([0.0, 0.0, 1.0, qw, qx, qy, qz])
            if frame_received(os[0], op[0], frame, t, t, upd):
                got.append(upd[9])
        flags[rate] = got
    window = int(2.0 * 10)  # 2 s of 10 Hz updates
    assert longest_run(flags[0.0]) >= window
    assert longest_run(flags[2e-3]) < window


# ---------------------------------------------------------------------------------------------
# frame misalignment


def test_frame_misalignment_from_the_hover_attitude():
    """The marker frame is rotated by a static (phi_m, theta_m) from the thrust axis. In
    stationary hover the thrust opposes gravity, so the mean attitude the mocap reports is the
    misalignment (Sec. V-B). One vehicle yawed, one not.

    Tolerance 1.5 mrad (0.09 deg): the frames carry 1.7 mrad (0.1 deg) of noise per axis and the
    true attitude jitters by ~1-3 mrad in hover; the mean of 80 frames 50 ms apart has a standard
    error of ~0.3 mrad. Calibrating it out must make the ground station's attitude the true one
    to the same tolerance (before: off by the full 20-50 mrad misalignment).
    """
    b = sim.new_batch(2, seeds=[7, 8])
    mis_phi = np.array([0.03, -0.05])
    mis_theta = np.array([-0.02, 0.04])
    b.mp["misalign_phi"] = mis_phi
    b.mp["misalign_theta"] = mis_theta
    b.mission["yaw"] = [0.0, 0.8]
    sim.prepare(b)
    run_chunks(b, 4.0)  # let the hover settle on the misaligned frame
    meas, true = [], []

    def look(b, t):
        meas.append(np.stack([b.ob["phi"], b.ob["theta"]], -1))
        true.append([quat_to_euler(*q)[:0:-1] for q in b.ps["quat"]])  # (phi, theta)

    run_chunks(b, 8.0, chunk=0.05, every=look)
    meas, true = np.array(meas), np.array(true)
    assert np.abs(true).max() < 0.005  # level: the thrust opposes gravity
    for i in range(2):
        assert np.abs(meas[:, i] - true[:, i]).mean() > 0.015  # uncalibrated: visibly off
        phi_m, theta_m = frame_misalignment(meas[:, i, 0], meas[:, i, 1])
        assert phi_m == pytest.approx(mis_phi[i], abs=1.5e-3)
        assert theta_m == pytest.approx(mis_theta[i], abs=1.5e-3)
        b.op["misalign_phi"][i], b.op["misalign_theta"][i] = phi_m, theta_m
    meas, true = [], []
    run_chunks(b, 10.0, chunk=0.05, every=look)
    meas, true = np.array(meas), np.array(true)
    for i in range(2):
        err = (meas[:, i] - true[:, i]).mean(axis=0)
        assert np.all(np.abs(err) < 1.5e-3), err
