"""The motion-capture system of Section II-C: pose of each vehicle at 200 Hz with ~0.1 mm and
~0.1 deg precision. A vehicle can be occluded, the whole system can be out, and the marker frame can
be misaligned from the thrust axis by a static rotation (what calibration V-B recovers).
"""

from __future__ import annotations

import math

from vehicle.jit import jit
from vehicle.records import Field, RecordSpec
from vehicle.rng import normal
from vehicle.rotation import euler_to_quat, quat_mul

MOCAP_PARAMS = RecordSpec(
    "mocap_params",
    [
        Field("rate_hz", 200.0, doc="frames per second"),
        Field("pos_noise", 1e-4, doc="position noise (1 sigma), m"),
        Field("att_noise", math.radians(0.1), doc="attitude noise (1 sigma) per axis, rad"),
        Field("misalign_phi", 0.0, doc="marker-frame roll misalignment, rad"),
        Field("misalign_theta", 0.0, doc="marker-frame pitch misalignment, rad"),
    ],
)

MOCAP_STATE = RecordSpec(
    "mocap_state",
    [
        Field("visible", True, "?", doc="False while this vehicle is occluded"),
        Field("outage", False, "?", doc="True while the whole system is out"),
        Field("seq", 0, "i8"),
        Field("rng", 1, "u8"),
        Field("rng_has_spare", False, "?"),
        Field("rng_spare", 0.0),
    ],
)


@jit
def marker(mp) -> tuple[float, float, float, float]:
    """The rotation from the body frame to the marker frame: the static misalignment, as a
    quaternion (a caller measuring often may compute it once)."""
    return euler_to_quat(0.0, mp.misalign_theta, mp.misalign_phi)


@jit
def measure(ms, mp, pos, quat, out, mq=None) -> bool:
    """One frame: write (x, y, z, qw, qx, qy, qz) into out; False if the vehicle is not seen.
    ``mq`` is :func:`marker` of mp (None: computed here)."""
    if ms.outage or not ms.visible:
        return False
    out[0] = pos[0] + mp.pos_noise * normal(ms)
    out[1] = pos[1] + mp.pos_noise * normal(ms)
    out[2] = pos[2] + mp.pos_noise * normal(ms)
    # marker frame = body frame rotated by the misalignment, then a small noise rotation
    mw, mx, my, mz = marker(mp) if mq is None else mq
    aw, ax, ay, az = quat_mul(quat[0], quat[1], quat[2], quat[3], mw, mx, my, mz)
    nx = 0.5 * mp.att_noise * normal(ms)
    ny = 0.5 * mp.att_noise * normal(ms)
    nz = 0.5 * mp.att_noise * normal(ms)
    nw = math.sqrt(max(0.0, 1.0 - nx * nx - ny * ny - nz * nz))
    bw, bx, by, bz = quat_mul(aw, ax, ay, az, nw, nx, ny, nz)
    out[3] = bw
    out[4] = bx
    out[5] = by
    out[6] = bz
    ms.seq += 1
    return True


def set_noise(mp, v) -> None:
    """Fill one MOCAP_PARAMS record's measurement noise from a [vehicle] table
    (:class:`vehicle.config.Vehicle`): what the simulator and the live service measure with."""
    mp["pos_noise"] = v.mocap_pos_noise
    mp["att_noise"] = math.radians(v.mocap_att_noise_deg)
