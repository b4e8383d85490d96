"""Takeover latency of the live fleet: from the last command received to the emergency controller.

Flies N vehicles, then cuts one vehicle's command link through the fault API R times (clearing it
after each takeover). Onboard latency = time of the emergency transition minus the time the last
command was accepted, both on the vehicle's clock (Telemetry.t - cmd_age). Wall latency = fault
published -> emergency seen in telemetry (adds the fault's propagation and the 30 Hz telemetry).
Also kills the mocap service (SIGKILL) once and times kill -> every vehicle in emergency. The
vehicles are packed into processes as `arena up` packs them.

    .venv/bin/python bench/bench_takeover.py --vehicles 3 --repeats 10
    .venv/bin/python bench/bench_takeover.py --vehicles 200 --repeats 100
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from arena.launcher import auto_per_process  # noqa: E402
from channels import fault_board  # noqa: E402
from tests.live_helpers import LiveArena  # noqa: E402


def _emergency_since(arena, vid, t_min):
    for tr in arena.tel[vid].transitions:
        if tr.dst == "emergency_hover" and tr.t > t_min:
            return tr
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=10)
    a = ap.parse_args(argv)
    arena = LiveArena(Path(tempfile.mkdtemp(prefix="bench-takeover-")))
    onboard, wall = [], []
    try:
        k = auto_per_process(a.vehicles)
        ids = arena.start_fleet(a.vehicles, "hover", per_process=k, truth=False, batched=True)
        arena.wait(lambda: arena.all_flying(ids), 120.0, "fleet flying")
        print(f"{a.vehicles} vehicles, {-(-a.vehicles // k)} processes of <= {k}", flush=True)
        time.sleep(1.0)
        for r in range(a.repeats):
            vid = ids[r % len(ids)]
            arena.pump()
            t_min = arena.tel[vid].t
            t_pub = time.monotonic()
            f = fault_board.inject(arena.session, arena.arena, "command_loss", vid, source="test")
            arena.wait(
                lambda v=vid, t=t_min: _emergency_since(arena, v, t) is not None, 10.0, "takeover"
            )
            wall.append(time.monotonic() - t_pub)
            tr = _emergency_since(arena, vid, t_min)
            tel = arena.tel[vid]
            t_last_cmd = tel.t - tel.cmd_age
            onboard.append(tr.t - t_last_cmd)
            fault_board.clear(arena.session, arena.arena, fault_id=f.id, source="test")
            arena.wait(lambda v=vid: arena.tel[v].phase == "offboard", 10.0, "recovery")
            time.sleep(0.5)
        ob, wl = np.array(onboard) * 1e3, np.array(wall) * 1e3

        def dist(x):
            p = np.percentile(x, [50, 90, 99])
            return (
                f"mean {x.mean():.1f}, min {x.min():.1f}, p50 {p[0]:.1f}, p90 {p[1]:.1f},"
                f" p99 {p[2]:.1f}, max {x.max():.1f} ms"
            )

        print(
            f"command-link cut, {len(ob)} takeovers: last command -> emergency (onboard clock):"
            f" {dist(ob)} (firmware cmd_timeout is 50 ms)"
        )
        print(f"fault published -> emergency seen in telemetry: {dist(wl)}")
        worst = np.sort(ob)[-5:]
        print("worst 5 onboard:", ", ".join(f"{x:.1f}" for x in worst), "ms")
        print(f"load average {os.getloadavg()[0]:.2f}", flush=True)
        arena.pump()
        t_min = {v: arena.tel[v].t for v in ids}
        t_kill = time.monotonic()
        arena.kill("mocap", signal.SIGKILL)
        arena.wait(
            lambda: all(_emergency_since(arena, v, t_min[v]) is not None for v in ids),
            10.0,
            "mocap takeover",
        )
        print(
            f"mocap killed (SIGKILL) -> all {len(ids)} vehicles in emergency (seen in telemetry):"
            f" {(time.monotonic() - t_kill) * 1e3:.0f} ms"
        )
    finally:
        arena.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
