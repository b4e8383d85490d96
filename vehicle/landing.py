"""The aided profile's soft landing: hold a descent rate on the accelerometer-aided vertical
estimate, detect the touchdown, and only then cut the motors (Fig. 4 gains SOFT_LANDING).

Touchdown is an impact followed by support. The impact: the body-z specific force jumps by
more than ``touchdown_accel`` from its low-passed value in one step (the floor stops a vehicle
descending at 0.5 m/s within a step or two: hundreds of m/s^2). Support: for
``touchdown_still`` s after it the accelerometer reads more than the rotors give (the floor
carries the weight the descent loop no longer asks of them: a^B_z exceeds c_model by
SUPPORT), the gyros are quiet and the estimate is not descending fast. A bump in flight is an
impact without the support: the rotors still carry the vehicle, and the impact is forgotten.
No touchdown before ``landing_deadline`` (twice the expected descent plus ``landing_margin``):
the motors are cut as at the end of the paper's timed landing.
"""

from __future__ import annotations

from vehicle.jit import jit
from vehicle.phases import SOFT_LANDING

STILL_SPEED = 0.3  # m/s: |v_z| estimate below this is no descent
SUPPORT = 1.0  # m/s^2: a^B_z above c_model by this much is the floor carrying the vehicle
STILL_RATE = 0.5  # rad/s: |gyro| below this is no rotation
FORGET = 1.0  # s: an impact without stillness this long after it was a bump
AZ_TAU = 0.05  # s: low-pass of the specific force the impact is measured against


@jit
def start(fw, fp, t: float) -> None:
    """Arm the detector as the soft landing starts, from height h above the floor."""
    h = max(fw.z_meas, fw.pos_hat[2], 0.0)
    fw.landing_deadline = t + 2.0 * h / fp.descent_rate + fp.landing_margin
    fw.td_impact = False
    fw.touchdown = False
    fw.td_still = t


@jit
def observe(fw, fp, accel, gyro, t: float) -> None:
    """One step of the detector (every step: the low-pass runs in every phase); sets
    ``touchdown`` for the supervisor in the soft landing."""
    az = accel[2]
    gain = min(1.0, fp.dt / AZ_TAU)
    fw.td_sup += (az - fw.c_model - fw.td_sup) * gain
    if fw.phase != SOFT_LANDING:
        fw.td_az += (az - fw.td_az) * gain
        return
    if not fw.td_impact and abs(az - fw.td_az) > fp.touchdown_accel:
        fw.td_impact = True
        fw.td_t = t
        fw.td_still = t
    fw.td_az += (az - fw.td_az) * gain
    if not fw.td_impact:
        return
    quiet = abs(gyro[0]) < STILL_RATE and abs(gyro[1]) < STILL_RATE and abs(gyro[2]) < STILL_RATE
    if fw.td_sup > SUPPORT and abs(fw.v_hat[2]) < STILL_SPEED and quiet:
        if t - fw.td_still >= fp.touchdown_still:
            fw.touchdown = True
    else:
        fw.td_still = t
        if t - fw.td_t > FORGET:
            fw.td_impact = False
