"""What every long-running arena process (vehicle, mocap, ground station, router, `arena up`) does
at its start, in its loop and at its stop, written once.

- SIGINT / SIGTERM only raise a flag (:class:`SignalStop`): the process leaves its loop at the
  next iteration and runs its own shutdown (tokens undeclared, sessions closed, a last line of
  counts), which lets `arena up` and the tests stop a fleet without orphans.
- The garbage collector is frozen once the long-lived objects exist (:func:`freeze_gc`): numba
  and zenoh leave ~10^5 of them, and a full collection takes 20-50 ms, longer than the vehicles'
  command timeout.
- Real-time loops run under SCHED_FIFO (:func:`realtime`), as flight firmware does, and pace
  themselves against the monotonic clock (:class:`Pacer`).
"""

from __future__ import annotations

import gc
import os
import signal
import time
from collections.abc import Iterable
from typing import Any

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

RT_PRIORITY_ENV = "ARENA_RT_PRIORITY"


def rt_priority() -> int:
    """The SCHED_FIFO priority of the 800 Hz vehicle loops (``ARENA_RT_PRIORITY``, default 10;
    0 turns real-time scheduling off). Zenoh's threads and the other services run at half of it."""
    raw = os.environ.get(RT_PRIORITY_ENV, "").strip() or "10"
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"{RT_PRIORITY_ENV}={raw!r}: expected an integer in 0..99") from None
    if not 0 <= value <= 99:
        raise ValueError(f"{RT_PRIORITY_ENV}={raw!r}: expected an integer in 0..99")
    return value


def realtime(priority: int) -> str:
    """Give the calling thread SCHED_FIFO ``priority`` (0: ordinary scheduling); what it did, for
    the log.

    A woken loop then preempts ordinary work instead of queueing behind it, which with tens of
    processes on two cores is what keeps steps on time. Threads started afterwards inherit it, so
    a process calls it at half priority before opening its Zenoh session (its I/O threads then
    deliver a message without waiting behind ordinary work) and at full priority for its loop.
    The loops sleep most of each period, and the kernel's RT throttling caps any runaway.

    Where SCHED_FIFO is refused (no CAP_SYS_NICE; or a container whose cgroup has no real-time
    budget, as Docker gives by default on cgroup v1 hosts) but a lower nice value is allowed, the
    thread gets nice ``-(priority + 5)`` instead: ordinary scheduling, with a weight that lets a
    starting process (an `arena status`) take only a sliver of its core.
    """
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return "normal scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        pass
    else:
        return f"SCHED_FIFO {priority}"
    nice = -min(20, priority + 5)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)  # Linux: this thread, inherited by new ones
    except OSError:
        return "normal scheduling (no permission for SCHED_FIFO)"
    return f"nice {nice} (no permission for SCHED_FIFO)"


def realtime_allowed() -> bool:
    """May this process's threads take SCHED_FIFO (root, CAP_SYS_NICE or an rtprio limit)? Tried
    on a throwaway thread, so the caller's own scheduling is left alone."""
    import threading

    if not hasattr(os, "sched_setscheduler"):
        return False
    ok: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            ok.append(True)
        except OSError:
            ok.append(False)

    t = threading.Thread(target=probe, daemon=True)
    t.start()
    t.join()
    return bool(ok and ok[0])


class SignalStop:
    """``flag`` (and ``signum``) set by SIGINT / SIGTERM while installed; ``restore`` puts the
    previous handlers back."""

    def __init__(self, signals: Iterable[int] = STOP_SIGNALS):
        self.flag = False
        self.signum = 0
        self._old = {s: signal.signal(s, self._on_signal) for s in signals}

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.flag = True
        self.signum = signum

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def freeze_gc() -> None:
    """Collect once, then move every object alive now out of the collector's reach."""
    gc.collect()
    gc.freeze()


def undeclare_quietly(*entities: Any) -> None:
    """Undeclare Zenoh tokens / subscribers at shutdown; one already gone (the session lost its
    router) must not keep the others from being undeclared."""
    for e in entities:
        try:
            e.undeclare()
        except Exception:
            pass


class Pacer:
    """A fixed-rate loop against the monotonic clock: tick k is due at ``t0 + k * period``.

    :meth:`tick` sleeps to the next deadline. A tick that starts more than one period after its
    deadline is counted ``late``; one more than ``resync`` s behind (descheduled, suspended)
    re-anchors the schedule (counted in ``resyncs``) instead of sprinting through the missed ticks.
    """

    def __init__(self, period: float, resync: float = 0.25):
        self.period = period
        self.resync = resync
        self.k = 0  # ticks done
        self.late = 0
        self.resyncs = 0
        self.t0 = time.monotonic()  # anchor

    def tick(self) -> float:
        """Wait for the next tick; return the monotonic time it started."""
        deadline = self.t0 + self.k * self.period
        now = time.monotonic()
        if now < deadline:
            time.sleep(deadline - now)
            now = time.monotonic()
        behind = now - deadline
        if behind > self.period:
            self.late += 1
            if behind > self.resync:
                self.t0 = now - self.k * self.period
                self.resyncs += 1
        self.k += 1
        return now
