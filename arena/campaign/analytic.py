"""The paper's design prediction, eq (25): under the emergency controller (24) the lateral speed
obeys v'' + 2 zeta omega_n v' + omega_n^2 v = 0, with v(0) = v0 and v'(0) = g theta0 from (23).

theta0 = 0 for the ideal vehicle (no drag, so no trim pitch at constant speed). A vehicle with drag
flies at a trim pitch; the emergency controller's model (no drag) then starts from
v'(0) = g theta_trim, which ``theta0 = trim`` shows. Rotational dynamics (27), the delay N and
estimation errors are left out, as in the paper's design.
"""

from __future__ import annotations

import math

from vehicle import hummingbird as hb
from vehicle.config import Vehicle


def velocity(t: float, v0: float, zeta: float, omega_n: float, a0: float = 0.0) -> float:
    """v(t) of (25) with v(0) = v0, v'(0) = a0, for any damping ratio."""
    w, z = omega_n, zeta
    if abs(z - 1.0) < 1e-9:  # critically damped
        return math.exp(-w * t) * (v0 + (a0 + w * v0) * t)
    if z < 1.0:
        wd = w * math.sqrt(1.0 - z * z)
        return math.exp(-z * w * t) * (
            v0 * math.cos(wd * t) + (a0 + z * w * v0) / wd * math.sin(wd * t)
        )
    s = w * math.sqrt(z * z - 1.0)
    r1, r2 = -z * w + s, -z * w - s
    a = (a0 - r2 * v0) / (r1 - r2)
    return a * math.exp(r1 * t) + (v0 - a) * math.exp(r2 * t)


def speed_after(
    t: float, v0: float, zeta: float, omega_n: float, theta0: float = 0.0, g: float = hb.G
) -> float:
    """|v(t)| for v(0) = v0 and v'(0) = g theta0 (theta0 in rad)."""
    return abs(velocity(t, v0, zeta, omega_n, g * theta0))


def trim_pitch(v: Vehicle, speed: float, g: float = hb.G) -> float:
    """Pitch (rad) that balances this vehicle's drag at ``speed`` m/s along +x in still air.

    The thrust vector must cancel gravity and the body-frame drag (linear rotor drag, quadratic
    frame drag, as in vehicle.plant), whose body components depend on the pitch: a fixed point.
    """
    theta = 0.0
    for _ in range(100):
        ub, wb = speed * math.cos(theta), speed * math.sin(theta)  # body x, z airspeed
        dx = -v.rotor_drag * ub - v.frame_drag_xy * ub * abs(ub)
        dz = -v.rotor_drag_z * wb - v.frame_drag_z * wb * abs(wb)
        # drag rotated to the inertial frame (pitch only), per unit mass
        ax = math.cos(theta) * dx + math.sin(theta) * dz
        az = -math.sin(theta) * dx + math.cos(theta) * dz
        new = math.atan2(-ax, g - az)
        if abs(new - theta) < 1e-12:
            break
        theta = new
    return theta


def prediction(v0: float, zeta: float, omega_n: float, hover_time: float, theta0: float) -> dict:
    """The summary.json record of one case's prediction."""
    vel = velocity(hover_time, v0, zeta, omega_n, hb.G * theta0)
    return {
        "theta0_deg": math.degrees(theta0),
        "velocity_after_hover": vel,
        "speed_after_hover": abs(vel),
    }
