"""The flight recorder under load: `arena record` of `arena up --vehicles N` for ``--minutes``.

Runs the fleet (secure, hover, no dashboard) on free loopback ports with a private state
directory, waits for every vehicle in offboard flight, then runs `arena record --duration` as
its own process and measures: its CPU time (user + system, from the kernel's accounting of the
child) over the wall time; what it wrote per kind of channel; messages lost (sequence gaps per
channel, from the file itself); bytes per vehicle-minute; and whether the fleet stayed on
schedule meanwhile (late 800 Hz steps per vehicle, from the recorded telemetry, and the largest
command latency publish -> use it reported). Not a test: docs/performance.md keeps the figures.

    .venv/bin/python bench/bench_record.py [--vehicles 50] [--minutes 10]
"""

from __future__ import annotations

import argparse
import collections
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.profile_fleet import _threads  # noqa: E402
from channels import flight_log as fl  # noqa: E402
from tests.live_helpers import ArenaUp  # noqa: E402

SEQ_KINDS = ("telemetry", "cmd", "update", "truth")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=50)
    ap.add_argument("--minutes", type=float, default=10.0)
    a = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # a killed bench stops its fleet
    tmp = Path(tempfile.mkdtemp(prefix="bench-record-"))
    up = ArenaUp(a.vehicles, "--mission", "hover", "--no-dashboard", state=tmp / "state")
    out = tmp / "fleet.mcap"
    try:
        up.wait_flying()
        print(f"{a.vehicles} vehicles flying; recording {a.minutes:g} min", file=sys.stderr)
        load0 = os.getloadavg()
        before = os.times()
        t0 = time.monotonic()
        rec = subprocess.Popen(
            up.tool("record", "--out", str(out), "--duration", str(60.0 * a.minutes)),
            cwd=ROOT, env=up.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        threads: dict[str, float] = {}
        while rec.poll() is None:  # its threads' CPU, read until it is about to exit
            threads = _threads(rec.pid) or threads
            time.sleep(1.0)
        stdout, stderr = rec.communicate()
        wall = time.monotonic() - t0
        after = os.times()
        load1 = os.getloadavg()
    finally:
        up.stop()
    if rec.returncode != 0:
        print(stderr, file=sys.stderr)
        return 1
    cpu = (after.children_user - before.children_user) + (
        after.children_system - before.children_system
    )
    counts: collections.Counter = collections.Counter()
    gaps: collections.Counter = collections.Counter()
    last: dict[str, int] = {}
    late: dict[str, list] = {}
    lat_max = 0.0
    for topic, schema, _, data in fl.read(out):
        parts = topic.split("/")
        kind = parts[4] if len(parts) > 4 else parts[-1]
        counts[kind] += 1
        if kind not in SEQ_KINDS:
            continue
        m = fl.decode(schema, data)
        if topic in last and m.seq > last[topic] + 1:
            gaps[kind] += m.seq - last[topic] - 1
        last[topic] = max(m.seq, last.get(topic, m.seq))
        if kind == "telemetry":
            first = late.setdefault(m.id, [m.steps, m.late_steps, m.steps, m.late_steps])
            first[2], first[3] = m.steps, m.late_steps
            if m.cmd_latency_ms == m.cmd_latency_ms:  # not NaN
                lat_max = max(lat_max, m.cmd_latency_ms)
    size = out.stat().st_size
    frac = [(v[3] - v[1]) / max(v[2] - v[0], 1) for v in late.values()]
    print(f"recorder: {wall:.0f} s wall, CPU {cpu:.1f} s = {100 * cpu / wall:.1f} % of one core")
    top = sorted(threads.items(), key=lambda kv: -kv[1])[:5]
    print("  by thread (% of one core): " + ", ".join(f"{k} {100 * v / wall:.1f}" for k, v in top))
    for kind in sorted(counts):
        g = f", {gaps[kind]} lost (sequence gaps)" if kind in SEQ_KINDS else ""
        print(f"  {kind:<10} {counts[kind]:>10} messages{g}")
    vmin = a.vehicles * wall / 60.0
    print(f"file: {size / 1e6:.1f} MB, {size / 1e6 / vmin:.2f} MB per vehicle-minute")
    print(
        f"fleet while recording: late steps max {100 * max(frac):.3f} % / mean "
        f"{100 * sum(frac) / len(frac):.3f} % over {len(frac)} vehicles; largest command "
        f"latency publish -> use {lat_max:.2f} ms"
    )
    print(f"load average {load0[0]:.2f} before, {load1[0]:.2f} after; {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())
