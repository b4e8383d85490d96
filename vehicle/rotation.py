"""Attitude helpers: quaternions (w, x, y, z) and the yaw-pitch-roll Euler angles of eqs (8)-(10).

R^IB(psi, theta, phi) = R3(psi) R2(theta) R1(phi), as in the paper.
"""

from __future__ import annotations

import math

import numpy as np

from vehicle.jit import jit


@jit
def quat_to_R(qw: float, qx: float, qy: float, qz: float, R: np.ndarray) -> None:
    """Fill the 3x3 rotation matrix R^IB of a unit quaternion."""
    R[0, 0] = 1.0 - 2.0 * (qy * qy + qz * qz)
    R[0, 1] = 2.0 * (qx * qy - qw * qz)
    R[0, 2] = 2.0 * (qx * qz + qw * qy)
    R[1, 0] = 2.0 * (qx * qy + qw * qz)
    R[1, 1] = 1.0 - 2.0 * (qx * qx + qz * qz)
    R[1, 2] = 2.0 * (qy * qz - qw * qx)
    R[2, 0] = 2.0 * (qx * qz - qw * qy)
    R[2, 1] = 2.0 * (qy * qz + qw * qx)
    R[2, 2] = 1.0 - 2.0 * (qx * qx + qy * qy)


@jit
def quat_to_euler(qw: float, qx: float, qy: float, qz: float) -> tuple[float, float, float]:
    """(psi, theta, phi) such that R = R3(psi) R2(theta) R1(phi), eqs (8)-(10)."""
    s = 2.0 * (qw * qy - qx * qz)  # = -R[2, 0] = sin(theta)
    s = min(1.0, max(-1.0, s))
    theta = math.asin(s)
    phi = math.atan2(2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy))
    psi = math.atan2(2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qy * qy + qz * qz))
    return psi, theta, phi


@jit
def euler_to_quat(psi: float, theta: float, phi: float) -> tuple[float, float, float, float]:
    """Unit quaternion of R3(psi) R2(theta) R1(phi)."""
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    return (
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    )


@jit
def quat_mul(
    aw: float, ax: float, ay: float, az: float, bw: float, bx: float, by: float, bz: float
) -> tuple[float, float, float, float]:
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@jit
def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
