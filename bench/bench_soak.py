"""Soak: unintended fail-safe entries of a fleet at rest, with `arena status` calls now and then.

Runs `python -m arena up --vehicles N` (secure, the dashboard included unless --no-dashboard) on
free loopback ports with a private state directory, waits for every vehicle in offboard flight,
then for ``--minutes`` watches the telemetry of every vehicle as an observer and runs `arena
status` every ``--status-every`` s. No fault is injected, so every entry into the fail-safe is
unintended; entries of two or more vehicles within 0.2 s of each other count as one fleet-wide
event. Also printed: each `arena status`'s wall time, the longest command age any vehicle showed
in telemetry and its late 800 Hz steps. Not a test: docs/performance.md keeps the figures.

    .venv/bin/python bench/bench_soak.py [--vehicles 8] [--minutes 10] [--status-every 30]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from channels import credentials, keys  # noqa: E402
from channels import messages as msg  # noqa: E402
from channels import session as zs  # noqa: E402
from tests.live_helpers import ArenaUp, free_port  # noqa: E402

FAILSAFE = ("emergency_hover", "crash_landing", "soft_landing", "motors_off")
FLEET_WINDOW = 0.2  # s: entries this close together are one event


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=8)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--status-every", type=float, default=30.0)
    ap.add_argument("--no-dashboard", action="store_true")
    a = ap.parse_args(argv)
    up = ArenaUp(
        a.vehicles,
        "--mission", "hover", "--dashboard-port", str(free_port()),
        *(["--no-dashboard"] if a.no_dashboard else []),
        state=Path(tempfile.mkdtemp(prefix="bench-soak-")),
    )  # fmt: skip
    session = None
    entries: list[tuple[float, str, str]] = []  # (wall time, id, reason)
    status_s: list[float] = []
    cmd_gap: dict[str, float] = {}
    late: dict[str, tuple[int, int]] = {}  # id -> (late steps at start, latest)
    try:
        up.wait_flying()
        store = credentials.load(up.env[credentials.STATE_ENV])
        session = zs.open_session(
            connect=[up.endpoint], credential=store.for_role("observer", "fma")
        )
        sub = session.declare_subscriber(
            keys.telemetry("fma", "*"), zenoh.handlers.RingChannel(100_000)
        )
        seen: set[tuple[str, float]] = set()
        t_start = time.monotonic()
        t_end = t_start + 60.0 * a.minutes
        t_status = t_start + a.status_every
        first = True
        while time.monotonic() < t_end:
            if up.proc.poll() is not None:
                raise RuntimeError("arena up exited:\n" + "".join(up.lines[-20:]))
            while (s := sub.try_recv()) is not None:
                try:
                    tel = msg.decode(s.payload.to_bytes(), msg.Telemetry)
                except msg.RejectedMessage:
                    continue
                for tr in tel.transitions:
                    if (tel.id, tr.t) in seen:
                        continue
                    seen.add((tel.id, tr.t))
                    if not first and tr.dst in FAILSAFE and tr.src == "offboard":
                        entries.append((time.time(), tel.id, tr.reason))
                        print(f"  entry: {tel.id} {tr.reason} at {time.strftime('%T')}")
                if tel.phase == "offboard":
                    cmd_gap[tel.id] = max(cmd_gap.get(tel.id, 0.0), tel.cmd_age)
                l0 = late.get(tel.id, (tel.late_steps, 0))[0]
                late[tel.id] = (l0, tel.late_steps)
            first = first and time.monotonic() - t_start < 1.0  # the history at join is old
            if time.monotonic() >= t_status:
                t_status += a.status_every
                ts = time.monotonic()
                subprocess.run(up.tool("status"), cwd=ROOT, env=up.env,
                               stdout=subprocess.DEVNULL, check=True)  # fmt: skip
                status_s.append(time.monotonic() - ts)
            time.sleep(0.01)
    finally:
        if session is not None:
            session.close()
        up.stop()
    events: list[list[tuple[float, str, str]]] = []
    for e in sorted(entries):
        if events and e[0] - events[-1][-1][0] <= FLEET_WINDOW:
            events[-1].append(e)
        else:
            events.append([e])
    fleet = [ev for ev in events if len({v for _, v, _ in ev}) >= 2]
    print(
        f"soak: {a.vehicles} vehicles, {a.minutes:g} min at rest, `arena status` x{len(status_s)}"
    )
    print(f"  unintended fail-safe entries: {len(entries)} ({len(events)} events)")
    print(f"  fleet-wide events (>= 2 vehicles within {FLEET_WINDOW:g} s): {len(fleet)}")
    for ev in events:
        print(f"    {time.strftime('%T', time.localtime(ev[0][0]))}: {[(v, r) for _, v, r in ev]}")
    if status_s:
        print(f"  arena status: median {sorted(status_s)[len(status_s) // 2]:.2f} s, "
              f"max {max(status_s):.2f} s")  # fmt: skip
    if cmd_gap:
        worst = max(cmd_gap, key=cmd_gap.get)
        print(f"  longest command age in telemetry: {1e3 * cmd_gap[worst]:.0f} ms ({worst})")
    if late:
        print(f"  late 800 Hz steps during the soak: {sum(b - a for a, b in late.values())}")
    return 0 if not fleet else 1


if __name__ == "__main__":
    sys.exit(main())
