"""Live fleet benchmark: how many vehicles keep their 800 Hz schedule, and command latency.

Starts a router, the mocap service, the ground station and N vehicles (``--per-process K`` hosts K
per process) on loopback, lets them fly for ``--seconds``, then prints from telemetry: late steps
per vehicle (a step starting > 1 period after its deadline), how many vehicles stayed on schedule
(< 1 % late), how many are flying under offboard control, and the command latency (offboard publish
to firmware use, Command.sent_ns against the vehicle's clock) p50 / p99.

    .venv/bin/python bench/bench_fleet.py --vehicles 6
    .venv/bin/python bench/bench_fleet.py --vehicles 24 --per-process 8
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from tests.live_helpers import LiveArena  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=6)
    ap.add_argument("--per-process", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--mission", default="circle", choices=("hover", "circle", "line"))
    a = ap.parse_args(argv)
    arena = LiveArena(Path(tempfile.mkdtemp(prefix="bench-fleet-")))
    try:
        ids = arena.start_fleet(a.vehicles, a.mission, per_process=a.per_process, truth=False)
        t0 = time.monotonic()
        try:
            arena.wait(lambda: arena.all_flying(ids, 0.5), 90.0, "fleet flying")
            print(f"fleet airborne after {time.monotonic() - t0:.1f} s")
        except AssertionError:
            print("not every vehicle got airborne within 90 s")
        start = {v: arena.tel.get(v) for v in ids}
        arena.tel_history.clear()
        time.sleep(a.seconds)
        arena.pump()
        lat = np.array(
            [
                t.cmd_latency_ms
                for h in arena.tel_history.values()
                for t in h
                if math.isfinite(t.cmd_latency_ms)
            ]
        )
        on_schedule = flying = 0
        worst = 0.0
        fracs = []
        for v in ids:
            t, s = arena.tel.get(v), start.get(v)
            if t is None or s is None:
                print(f"{v}: no telemetry")
                continue
            steps = t.steps - s.steps
            late = t.late_steps - s.late_steps
            frac = late / max(steps, 1)
            worst = max(worst, frac)
            fracs.append(frac)
            on_schedule += frac < 0.01
            flying += t.phase == "offboard"
        print(
            f"{a.vehicles} vehicles ({a.per_process} per process) on 2 cores, {a.seconds:.0f} s:"
            f" {on_schedule}/{a.vehicles} on schedule (< 1 % late steps;"
            f" worst {100 * worst:.2f} %),"
            f" {flying}/{a.vehicles} in offboard flight"
        )
        if fracs:
            print(
                f"late steps per vehicle: median {100 * np.median(fracs):.2f} %,"
                f" best {100 * min(fracs):.2f} %, worst {100 * worst:.2f} %"
            )
        phases = {}
        for v in ids:
            if v in arena.tel:
                phases[arena.tel[v].phase] = phases.get(arena.tel[v].phase, 0) + 1
        print("phases at the end:", phases)
        if lat.size:
            print(
                f"command latency (publish -> firmware) over {lat.size} samples:"
                f" p50 {np.percentile(lat, 50):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms,"
                f" max {lat.max():.2f} ms"
            )
    finally:
        arena.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
