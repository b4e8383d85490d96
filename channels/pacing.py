"""Fixed-rate loops of the live services, against the monotonic clock (ARCHITECTURE.md, "Time").

The mocap service (200 Hz) and the ground station (500 Hz tick) pace themselves the same way:
sleep to the next deadline; a loop further behind than ``resync`` (descheduled, suspended)
re-anchors its schedule instead of sprinting through the missed ticks.
"""

from __future__ import annotations

import time


class Pacer:
    def __init__(self, period: float, resync: float = 0.25):
        self.period = period
        self.resync = resync
        self.k = 0  # ticks done
        self.t0 = time.monotonic()  # anchor: tick k is due at t0 + k * period

    def tick(self) -> float:
        """Wait for the next tick; return the monotonic time it started."""
        deadline = self.t0 + self.k * self.period
        now = time.monotonic()
        if now < deadline:
            time.sleep(deadline - now)
            now = time.monotonic()
        elif now - deadline > self.resync:
            self.t0 = now - self.k * self.period
        self.k += 1
        return now
