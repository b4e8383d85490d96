"""The high-level controller of Section II-C (~60 Hz): from the offboard estimate and a mission
reference to the command (c, p, q, r) sent over the command channel.

Position PID with acceleration and drag feed-forward gives a desired acceleration; its thrust
vector sets c and the desired attitude; a proportional attitude law on SO(3) gives body rates for
the onboard rate loop (26).
"""

from __future__ import annotations

import math

from arena.missions import reference
from vehicle.jit import jit
from vehicle.rotation import quat_to_R


@jit
def control(os, op, ms, t: float, cmd) -> None:
    """Write cmd = (c, p, q, r) for time t."""
    ref = os.ref
    reference(ms, t, ref)
    dt = op.period
    ax = ay = az = 0.0
    acc = (0.0, 0.0, 0.0)
    for i in range(3):
        e_p = ref[i] - os.pos[i]
        e_v = ref[3 + i] - os.vel[i]
        os.integral[i] = min(op.i_limit, max(-op.i_limit, os.integral[i] + e_p * dt))
        # identified drag of the vehicle, compensated ahead (linear rotor + quadratic frame)
        ff = op.drag_lin * os.vel[i] + op.drag_quad * os.vel[i] * abs(os.vel[i])
        a = ref[6 + i] + op.kp[i] * e_p + op.kd[i] * e_v + op.ki[i] * os.integral[i] + ff
        if i == 0:
            ax = a
        elif i == 1:
            ay = a
        else:
            az = a
    acc = (ax, ay, az + op.g)
    # tilt limit on the desired thrust vector
    h = math.sqrt(acc[0] ** 2 + acc[1] ** 2)
    vz = max(acc[2], 0.2 * op.g)
    max_h = vz * math.tan(op.max_tilt)
    if h > max_h:
        acc = (acc[0] * max_h / h, acc[1] * max_h / h, vz)
    else:
        acc = (acc[0], acc[1], vz)
    n = math.sqrt(acc[0] ** 2 + acc[1] ** 2 + acc[2] ** 2)
    b3x, b3y, b3z = acc[0] / n, acc[1] / n, acc[2] / n
    R = os.R
    quat_to_R(os.quat[0], os.quat[1], os.quat[2], os.quat[3], R)
    # c = thrust vector along the current body z axis
    c = acc[0] * R[0, 2] + acc[1] * R[1, 2] + acc[2] * R[2, 2]
    c = min(op.c_max, max(0.0, c))
    # desired attitude from b3 and the reference yaw
    yaw = ref[9]
    cx, cy = math.cos(yaw), math.sin(yaw)
    # b2 = b3 x b1c, b1 = b2 x b3
    b2x, b2y, b2z = -b3z * cy, b3z * cx, b3x * cy - b3y * cx
    nb2 = math.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
    b2x, b2y, b2z = b2x / nb2, b2y / nb2, b2z / nb2
    b1x, b1y, b1z = b2y * b3z - b2z * b3y, b2z * b3x - b2x * b3z, b2x * b3y - b2y * b3x
    Rd = os.Rd
    Rd[0, 0], Rd[1, 0], Rd[2, 0] = b1x, b1y, b1z
    Rd[0, 1], Rd[1, 1], Rd[2, 1] = b2x, b2y, b2z
    Rd[0, 2], Rd[1, 2], Rd[2, 2] = b3x, b3y, b3z
    # e_R = 1/2 vee(Rd^T R - R^T Rd); rates = -k e_R
    e = os.E
    for i in range(3):
        for j in range(3):
            s1 = 0.0
            s2 = 0.0
            for k in range(3):
                s1 += Rd[k, i] * R[k, j]
                s2 += R[k, i] * Rd[k, j]
            e[i, j] = s1 - s2
    ex = 0.5 * e[2, 1]
    ey = 0.5 * e[0, 2]
    ez = 0.5 * e[1, 0]
    cmd[0] = c
    cmd[1] = min(op.rate_max, max(-op.rate_max, -op.k_att * ex))
    cmd[2] = min(op.rate_max, max(-op.rate_max, -op.k_att * ey))
    cmd[3] = min(op.rate_max, max(-op.rate_max, -op.k_yaw * ez))
