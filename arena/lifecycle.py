"""What every long-running arena process (vehicle, mocap, ground station, `arena up`) does at its
start and stop, written once.

- SIGINT / SIGTERM only raise a flag: the process leaves its loop at the next iteration and runs
  its own shutdown (tokens undeclared, sessions closed, a last line of counts), which is what lets
  `arena up` and the tests stop a fleet without orphans or half-written state.
- The garbage collector is frozen once the long-lived objects exist: numba and zenoh leave ~10^5
  of them, and a full collection takes 20-50 ms, longer than the vehicles' command timeout.
"""

from __future__ import annotations

import gc
import signal
from collections.abc import Iterable
from typing import Any

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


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
