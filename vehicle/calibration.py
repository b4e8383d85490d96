"""Calibration, Section V-B: gyro bias at power-on and in stationary hover, thrust factors gamma_i
from (31), and the static measurement-frame misalignment from the hover attitude.

The onboard parts accumulate inside the firmware step (no clock, no allocation); the solutions are
closed-form so they compile without LAPACK.
"""

from __future__ import annotations

import numpy as np

from vehicle.jit import jit
from vehicle.phases import IDLE, OFFBOARD


@jit
def accumulate(fw, fp, gyro, t: float) -> None:
    """Run the power-on and the hover calibration windows; finish them when they are complete.

    Power-on: the mean gyro over the first ``bias_cal_time`` (2 s) while idle on the ground.
    Hover: while updates say the hover is stationary, average the gyro (true rate ~ 0) and the
    motor commands over the same time, then set the bias and solve (31) for gamma.
    """
    if not fw.poweron_cal_done:
        if fw.phase != IDLE:
            fw.poweron_cal_done = True  # flew before the window ended: keep the prior bias
            return
        for i in range(3):
            fw.cal_gyro[i] += gyro[i]
        fw.cal_n += 1
        if t - fw.cal_t0 >= fp.bias_cal_time:
            for i in range(3):
                fw.gyro_bias_hat[i] = fw.cal_gyro[i] / fw.cal_n
            fw.poweron_cal_done = True
            fw.n_calibrations += 1
            _reset(fw, t)
        return
    if not fp.auto_calibrate:
        return
    if fw.phase != OFFBOARD or not fw.stationary or t - fw.t_update > 0.25:
        _reset(fw, t)
        return
    for i in range(3):
        fw.cal_gyro[i] += gyro[i]
    for i in range(4):
        fw.cal_f[i] += fw.f_cmd[i]
    fw.cal_n += 1
    if t - fw.cal_t0 >= fp.bias_cal_time:
        n = fw.cal_n
        for i in range(3):
            fw.gyro_bias_hat[i] = fw.cal_gyro[i] / n
        g0, g1, g2, g3 = thrust_factors(
            fw.cal_f[0] / n, fw.cal_f[1] / n, fw.cal_f[2] / n, fw.cal_f[3] / n, fp.m_B, fp.g
        )
        fw.gamma_hat[0] = g0
        fw.gamma_hat[1] = g1
        fw.gamma_hat[2] = g2
        fw.gamma_hat[3] = g3
        fw.n_calibrations += 1
        _reset(fw, t)


@jit
def _reset(fw, t: float) -> None:
    fw.cal_n = 0
    fw.cal_t0 = t
    for i in range(3):
        fw.cal_gyro[i] = 0.0
    for i in range(4):
        fw.cal_f[i] = 0.0


@jit
def thrust_factors(f1c: float, f2c: float, f3c: float, f4c: float, m: float, g: float):
    """Solve (31) for gamma given the mean hover motor commands f_i^c.

    Rows 1-3 (zero moments) force gamma_i f_i^c to be equal for all rotors; row 4 (thrust = m g)
    fixes that common value to m g / 4. So gamma_i = m g / (4 f_i^c), independent of l and kappa.
    """
    w = m * g / 4.0
    return w / f1c, w / f2c, w / f3c, w / f4c


def thrust_factor_matrix(f_c: np.ndarray, l: float, kappa: float, m: float) -> np.ndarray:
    """The left-hand matrix of (31), for checking :func:`thrust_factors` against a linear solve."""
    f1, f2, f3, f4 = f_c
    return np.array(
        [
            [0.0, l * f2, 0.0, -l * f4],
            [-l * f1, 0.0, l * f3, 0.0],
            [kappa * f1, -kappa * f2, kappa * f3, -kappa * f4],
            [f1 / m, f2 / m, f3 / m, f4 / m],
        ]
    )


def frame_misalignment(phi: np.ndarray, theta: np.ndarray) -> tuple[float, float]:
    """Static measurement-frame misalignment: in stationary hover the thrust opposes gravity, so
    the mean measured roll and pitch are the misalignment of the marker frame (Sec. V-B)."""
    return float(np.mean(phi)), float(np.mean(theta))


def gyro_bias(samples: np.ndarray) -> np.ndarray:
    """Mean of gyro samples (n, 3) taken while the vehicle is still: the bias estimate."""
    return np.asarray(samples, dtype=float).mean(axis=0)
