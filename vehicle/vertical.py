"""The aided profile's collective: the vertical channel held on the accelerometer-aided estimate,
and the thrust made to follow the measured specific force (the paper's Sec. VI outlook).

The paper's (30) sets c = (g - a) / (cos theta cos phi) open loop: a thrust-factor error delta
gamma climbs or sinks by g delta gamma T^2 / 2, inflow changes the thrust, and a vehicle caught
climbing keeps climbing (vertical acceleration, not speed, is held at zero). Here

    a_des = k_z (z_ref - z_hat) + k_vz (v_ref - v_z_hat)          hover: v_ref = 0
                                                                   soft landing: v_ref = -descent
    c_des = (g + a_des) / (cos theta cos phi)
    c     = c_des + s,  s' = k_sf (c_des - a^B_z)                  thrust feedback

so the rotors give what is asked whatever their gamma or inflow. Without thrust feedback the
collective is (30) divided by the learnt collective thrust factor; the soft landing still holds
its descent rate.
"""

from __future__ import annotations

import math

from vehicle.jit import jit
from vehicle.phases import CRASH_LANDING, SOFT_LANDING

SF_LIMIT = 3.0  # m/s^2: the specific-force loop corrects at most this (30 % of g)


@jit
def collective(fw, fp, ph: int, accel) -> float:
    """c for this step of the emergency hover, crash landing or soft landing."""
    tilt = max(math.cos(fw.theta_hat) * math.cos(fw.phi_hat), 0.25)
    if ph == SOFT_LANDING:
        a = fp.k_vz * (-fp.descent_rate - fw.v_hat[2])
    elif ph == CRASH_LANDING:
        a = -fp.crash_accel
    elif fp.thrust_feedback:
        a = fp.k_z * (fw.z_ref - fw.pos_hat[2]) - fp.k_vz * fw.v_hat[2]
    else:
        a = 0.0
    c = (fp.g + a) / tilt
    if not fp.thrust_feedback:
        return c / (1.0 + fw.dgamma_hat) if fp.learning else c
    az = accel[2] - (fw.accel_bias_hat[2] if fp.learning else 0.0)
    s = fw.sf_int + fp.k_sf * (c - az) * fp.dt
    fw.sf_int = min(SF_LIMIT, max(-SF_LIMIT, s))
    return max(c + fw.sf_int, 0.0)
