"""One onboard cycle of a simulated vehicle: firmware step, then plant step.

This is what a live vehicle process calls at 800 Hz for each hosted vehicle (M = 1 or K), the same
two functions the lockstep simulator calls inside its batch kernel.
"""

from __future__ import annotations

from vehicle import firmware, plant
from vehicle.jit import jit


@jit
def cycle(fw, fp, ps, pp, t: float) -> None:
    """Firmware on this step's gyro and accelerometer samples, then the plant under the new
    motor commands."""
    firmware.step(fw, fp, ps.gyro, ps.accel, t)
    plant.step(ps, pp, fw.f_cmd, t, fp.dt)


@jit
def cycle_all(fw, fp, ps, pp, t: float) -> None:
    """:func:`cycle` for every vehicle hosted by one process."""
    for i in range(fw.shape[0]):
        cycle(fw[i], fp[i], ps[i], pp[i], t)
