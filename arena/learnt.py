"""What a vehicle's learner has identified (vehicle.learner), kept across its flights: one JSON
file per vehicle id and arena in the state directory (channels.credentials.state_dir, the
``learnt/<arena>/`` folder), read when the vehicle process starts and written atomically every
SAVE_EVERY s and when it stops. A file that does not match the firmware's fields is ignored
with one line in the log: the vehicle starts from its priors, as a new vehicle would."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from arena.atomic import atomic_write
from channels.credentials import state_dir
from vehicle.firmware import LEARNT

SAVE_EVERY = 10.0  # s (wall clock)


class LearntMemory:
    def __init__(self, arena: str, ids: list[str], fw: np.ndarray, log=sys.stderr, root=None):
        self.dir = state_dir(root) / "learnt" / arena
        self.ids, self.fw, self.log = ids, fw, log
        self.t_saved = time.monotonic()
        for i, vid in enumerate(ids):
            self._load(i, vid)

    def path(self, vid: str) -> Path:
        return self.dir / f"{vid}.json"

    def _load(self, i: int, vid: str) -> None:
        p = self.path(vid)
        if not p.exists():
            return
        try:
            d = json.loads(p.read_text())
            for name in LEARNT:
                value = np.asarray(d[name], dtype=self.fw[name].dtype)
                if value.shape != self.fw[name][i].shape or not np.all(np.isfinite(value)):
                    raise ValueError(f"{name}: shape or value")
            for name in LEARNT:
                self.fw[name][i] = d[name]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"arena vehicle: {p}: ignored ({exc}); {vid} starts unlearnt", file=self.log)
            return
        n = int(self.fw["n_learnt"][i])
        print(f"arena vehicle: {vid} remembers {n} learnt samples ({p})", file=self.log)

    def save(self, force: bool = False) -> None:
        """Write every hosted vehicle's learnt values (at most every SAVE_EVERY s)."""
        now = time.monotonic()
        if not force and now - self.t_saved < SAVE_EVERY:
            return
        self.t_saved = now
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            for i, vid in enumerate(self.ids):
                if int(self.fw["n_learnt"][i]) == 0:
                    continue
                d = {name: _plain(self.fw[name][i]) for name in LEARNT}
                with atomic_write(self.path(vid)) as f:
                    f.write(json.dumps(d, allow_nan=False))
        except (OSError, ValueError) as exc:
            print(f"arena vehicle: cannot keep what it learnt: {exc}", file=self.log)


def _plain(x):
    v = np.asarray(x).tolist()
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError("not finite")
    return v
