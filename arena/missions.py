"""Reference trajectories for the high-level controller: hover, constant-velocity lines, circles and
waypoints. Each gives position, velocity and acceleration at time t (the controller's feed-forward).
"""

from __future__ import annotations

import math

from vehicle.jit import jit

HOVER = 0  # hold p0
LINE = 1  # p0 + v t, along velocity v (held at p0 before t_start)
CIRCLE = 2  # centre p0, radius a[0], speed a[1] (m/s), in the horizontal plane
WAYPOINTS = 3  # straight legs through wp[0..n-1] at speed a[1], looping

MAX_WAYPOINTS = 8


@jit
def reference(ms, t: float, out) -> None:
    """out = (x, y, z, vx, vy, vz, ax, ay, az, yaw) of mission record ms at time t."""
    for i in range(10):
        out[i] = 0.0
    out[9] = ms.yaw
    k = ms.kind
    tt = t - ms.t_start
    if k == LINE:
        tt = max(tt, 0.0)
        for i in range(3):
            out[i] = ms.p0[i] + ms.v[i] * tt
            out[3 + i] = ms.v[i]
    elif k == CIRCLE:
        r = ms.a[0]
        w = ms.a[1] / r if r > 0 else 0.0
        ph = w * tt
        out[0] = ms.p0[0] + r * math.cos(ph)
        out[1] = ms.p0[1] + r * math.sin(ph)
        out[2] = ms.p0[2]
        out[3] = -r * w * math.sin(ph)
        out[4] = r * w * math.cos(ph)
        out[6] = -r * w * w * math.cos(ph)
        out[7] = -r * w * w * math.sin(ph)
    elif k == WAYPOINTS and ms.n_wp > 1:
        _waypoints(ms, max(tt, 0.0), out)
    else:
        for i in range(3):
            out[i] = ms.p0[i]


@jit
def _waypoints(ms, tt: float, out) -> None:
    speed = max(ms.a[1], 1e-3)
    total = 0.0
    n = ms.n_wp
    for j in range(n):
        a, b = ms.wp[j], ms.wp[(j + 1) % n]
        total += math.sqrt((b[0] - a[0]) ** 2 + (b[1] - a[1]) ** 2 + (b[2] - a[2]) ** 2)
    if total <= 0:
        for i in range(3):
            out[i] = ms.wp[0][i]
        return
    s = (tt * speed) % total
    for j in range(n):
        a, b = ms.wp[j], ms.wp[(j + 1) % n]
        seg = math.sqrt((b[0] - a[0]) ** 2 + (b[1] - a[1]) ** 2 + (b[2] - a[2]) ** 2)
        if s <= seg or j == n - 1:
            f = s / seg if seg > 0 else 0.0
            for i in range(3):
                out[i] = a[i] + f * (b[i] - a[i])
                out[3 + i] = (b[i] - a[i]) / seg * speed if seg > 0 else 0.0
            return
        s -= seg


@jit
def land(ms, x: float, y: float, z: float, t: float, speed: float) -> None:
    """Switch mission record ms to a vertical descent at ``speed`` from (x, y, z), starting at t.

    Section III: when the data channel fails the ground station lands the vehicle with its
    regular controller, since the fail-safe could no longer rely on fresh onboard estimates.
    """
    ms.kind = LINE
    ms.p0[0] = x
    ms.p0[1] = y
    ms.p0[2] = z
    ms.v[0] = 0.0
    ms.v[1] = 0.0
    ms.v[2] = -speed
    ms.t_start = t
