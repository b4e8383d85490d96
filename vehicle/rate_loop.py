"""The onboard low-level controller, Section II-C: body rates by proportional feedback (26) and the
mixer that inverts (4)-(6) into four rotor thrusts, corrected by the calibrated thrust factors
gamma_hat (Sec. V-B) and saturated to what a rotor can give.
"""

from __future__ import annotations

from vehicle.jit import jit


@jit
def rate_loop(fw, fp, c: float, p_c: float, q_c: float, r_c: float) -> None:
    """(26) w' = k_q (w^c - w_hat) through the rigid body (3), then the mixer.

    Writes the motor commands fw.f_cmd and the moments/thrust the firmware believes it produces
    (fw.l_model, fw.c_model), which the estimator's prediction (17) uses.
    """
    ph, qh, rh = fw.rate_hat[0], fw.rate_hat[1], fw.rate_hat[2]
    # desired angular accelerations, (26)
    ap = fp.k_q * (p_c - ph)
    aq = fp.k_q * (q_c - qh)
    ar = fp.k_r * (r_c - rh)
    # moments from (3): l = I w' + w x I w
    lx = fp.I_xx * ap + qh * rh * (fp.I_zz - fp.I_yy)
    ly = fp.I_yy * aq + rh * ph * (fp.I_xx - fp.I_zz)
    lz = fp.I_zz * ar + ph * qh * (fp.I_yy - fp.I_xx)
    mix(fw, fp, c, lx, ly, lz)


@jit
def mix(fw, fp, c: float, lx: float, ly: float, lz: float) -> None:
    """Invert (4) and (6): thrusts giving collective m c and moments l, then gamma_hat, limits."""
    s = fp.m_B * c / 4.0
    a = lx / (2.0 * fp.l)
    b = ly / (2.0 * fp.l)
    k = lz / (4.0 * fp.kappa)
    want0 = s - b + k  # f1 on +x
    want1 = s + a - k  # f2 on +y
    want2 = s + b + k  # f3 on -x
    want3 = s - a - k  # f4 on -y
    fw.f_cmd[0] = _clip(want0 / fw.gamma_hat[0], fp)
    fw.f_cmd[1] = _clip(want1 / fw.gamma_hat[1], fp)
    fw.f_cmd[2] = _clip(want2 / fw.gamma_hat[2], fp)
    fw.f_cmd[3] = _clip(want3 / fw.gamma_hat[3], fp)
    # what the firmware believes the rotors now produce
    f1 = fw.f_cmd[0] * fw.gamma_hat[0]
    f2 = fw.f_cmd[1] * fw.gamma_hat[1]
    f3 = fw.f_cmd[2] * fw.gamma_hat[2]
    f4 = fw.f_cmd[3] * fw.gamma_hat[3]
    fw.c_model = (f1 + f2 + f3 + f4) / fp.m_B  # (6)
    fw.l_model[0] = fp.l * (f2 - f4)  # (4)
    fw.l_model[1] = fp.l * (f3 - f1)
    fw.l_model[2] = fp.kappa * (f1 - f2 + f3 - f4)


@jit
def _clip(f: float, fp) -> float:
    return min(fp.f_max, max(fp.f_min, f))


@jit
def motors_off(fw) -> None:
    for i in range(4):
        fw.f_cmd[i] = 0.0
    fw.c_model = 0.0
    fw.l_model[0] = 0.0
    fw.l_model[1] = 0.0
    fw.l_model[2] = 0.0
