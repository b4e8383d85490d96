"""Emergency controller, Section IV-B: lateral speed to zero through the angle loop (24), the
onboard rate loop (26) and thrust compensated for tilt (30); yaw is held.

With k_q >= 10 |zeta omega_n| the closed loop (27) behaves like the second-order system (25).
"""

from __future__ import annotations

import math

from vehicle.jit import jit


@jit
def lateral_rate_commands(fw, fp) -> tuple[float, float]:
    """(24) for both axes on the estimates: q^c from (theta, v_x), p^c from (phi, v_y).

    The angle is limited to +-angle_limit (60 deg) by bounding the rate that would push it further.
    """
    two_zeta_wn = 2.0 * fp.zeta * fp.omega_n
    wn2_g = fp.omega_n * fp.omega_n / fp.g
    q_c = -two_zeta_wn * fw.theta_hat - wn2_g * fw.v_hat[0]  # (24)
    p_c = -two_zeta_wn * fw.phi_hat + wn2_g * fw.v_hat[1]  # (24), y analogue: v_y' = -g phi
    return _limit(p_c, fw.phi_hat, fp), _limit(q_c, fw.theta_hat, fp)


@jit
def _limit(rate: float, angle: float, fp) -> float:
    lim = fp.angle_limit
    k = fp.angle_limit_gain
    return min(k * (lim - angle), max(-k * (lim + angle), rate))


@jit
def yaw_rate_command(fw, fp) -> float:
    """Hold the yaw found at onset (the paper assumes yaw constant, eq (14))."""
    e = fw.psi_hat - fw.psi_hold
    e = (e + math.pi) % (2.0 * math.pi) - math.pi
    return -fp.k_psi * e


@jit
def collective_thrust(fw, fp, downward_accel: float) -> float:
    """(30): c = (g - a) / (cos theta cos phi); a = 0 in hover, 1 m/s^2 in the crash landing."""
    tilt = math.cos(fw.theta_hat) * math.cos(fw.phi_hat)
    tilt = max(tilt, 0.25)
    return (fp.g - downward_accel) / tilt
