"""Live fleet benchmark: how many vehicles keep their 800 Hz schedule, and command latency.

Starts a router, the mocap service, the ground station and N vehicles (``--per-process K`` hosts K
per process) on loopback, lets them fly for ``--seconds``, then reports from telemetry: late steps
per vehicle (a step starting > 1 period after its deadline), how many vehicles stayed on schedule
(< 1 % late), how many are flying under offboard control, and two command latencies, both from
Command.sent_ns (the ground station's time.time_ns() before encoding) against the vehicle's
time.time_ns(), p50 / p99 over the telemetry samples:

* ``accept``: publish -> the firmware's receive_command accepted it, in the command subscriber's
  callback as it arrived (telemetry ``cmd_accept_ms``);
* ``use``: publish -> the end of the first 800 Hz step that used it (``cmd_latency_ms``), which
  adds the wait for that step (0-1.25 ms) and the step itself.

``--ping`` first measures the bare Zenoh one-way latency the same way (bench/zenoh_ping.py
``--one-way``: the same Command payload, client sessions through an ``arena router``-like router
process under SCHED_FIFO, the fleet's publisher QoS, 60 Hz, received on arrival and at an 800 Hz
loop's steps) and prints it above the table. CPU during the window: the
whole machine's busy share of its cores (/proc/stat), the arena processes' own share, and the
1-minute load average (other work on the machine shows up as busy - arena).

    .venv/bin/python bench/bench_fleet.py --vehicles 6
    .venv/bin/python bench/bench_fleet.py --vehicles 24 --per-process 8
    .venv/bin/python bench/bench_fleet.py --matrix 12:1,24:1,24:8,50:25,50:50   # one table
    .venv/bin/python bench/bench_fleet.py --ping --matrix 1:1,50:25 --seconds 10  # vs bare ping

A row passes (ok) when every vehicle is under 1 % late steps, every vehicle is in offboard flight
and the command latency p99 is under 5 ms.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from tests.live_helpers import LiveArena  # noqa: E402

LATE_OK = 0.01
P99_OK_MS = 5.0


def _cpu_times() -> tuple[float, float]:
    """(busy, total) jiffies of all cores."""
    with open("/proc/stat") as f:
        v = [float(x) for x in f.readline().split()[1:]]
    idle = v[3] + (v[4] if len(v) > 4 else 0.0)
    return sum(v) - idle, sum(v)


def _proc_jiffies(pids) -> float:
    tot = 0.0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                rest = f.read().rsplit(")", 1)[1].split()
            tot += float(rest[11]) + float(rest[12])  # utime + stime
        except (OSError, IndexError, ValueError):
            pass
    return tot


def cpu_window(pids, seconds: float) -> dict:
    """Sleep ``seconds``; the machine's busy share of all its cores over them (cpu_busy, %), the
    share of the processes ``pids`` on the same scale (cpu_arena) and the 1-minute load average."""
    b0, a0, p0 = *_cpu_times(), _proc_jiffies(pids)
    time.sleep(seconds)
    b1, a1, p1 = *_cpu_times(), _proc_jiffies(pids)
    return {
        "load1": os.getloadavg()[0],
        "cpu_busy": 100.0 * (b1 - b0) / max(a1 - a0, 1.0),
        "cpu_arena": 100.0 * (p1 - p0) / max(a1 - a0, 1.0),
        "ncpu": os.cpu_count() or 1,
    }


def run_one(n: int, per_process: int, seconds: float, mission: str, verbose: bool = True) -> dict:
    arena = LiveArena(Path(tempfile.mkdtemp(prefix="bench-fleet-")))
    row = {"n": n, "k": per_process, "procs": -(-n // per_process)}
    try:
        ids = arena.start_fleet(n, mission, per_process=per_process, truth=False, batched=True)
        t0 = time.monotonic()
        try:
            arena.wait(lambda: arena.all_flying(ids, 0.5), 90.0, "fleet flying")
            row["airborne_s"] = time.monotonic() - t0
        except AssertionError:
            row["airborne_s"] = math.nan
            if verbose:
                print("not every vehicle got airborne within 90 s")
        start = {v: arena.tel.get(v) for v in ids}
        arena.tel_history.clear()
        row.update(cpu_window([p.pid for p in arena.procs.values()], seconds))
        arena.pump()
        samples = [t for h in arena.tel_history.values() for t in h]
        lat = np.array([t.cmd_latency_ms for t in samples if math.isfinite(t.cmd_latency_ms)])
        acc = np.array([t.cmd_accept_ms for t in samples if math.isfinite(t.cmd_accept_ms)])
        fracs, flying, missing = [], 0, 0
        for v in ids:
            t, s = arena.tel.get(v), start.get(v)
            if t is None or s is None:
                missing += 1
                fracs.append(1.0)
                continue
            fracs.append((t.late_steps - s.late_steps) / max(t.steps - s.steps, 1))
            flying += t.phase == "offboard"
        row["late_max"] = max(fracs)
        row["late_med"] = float(np.median(fracs))
        row["on_schedule"] = sum(f < LATE_OK for f in fracs)
        row["flying"] = flying
        row["missing"] = missing
        row["lat_n"] = int(lat.size)
        row["p50"] = float(np.percentile(lat, 50)) if lat.size else math.nan
        row["p99"] = float(np.percentile(lat, 99)) if lat.size else math.nan
        row["lat_max"] = float(lat.max()) if lat.size else math.nan
        row["acc_p50"] = float(np.percentile(acc, 50)) if acc.size else math.nan
        row["acc_p99"] = float(np.percentile(acc, 99)) if acc.size else math.nan
        row["ok"] = bool(
            row["on_schedule"] == n and flying == n and lat.size and row["p99"] < P99_OK_MS
        )
    finally:
        arena.close()
    return row


HEADER = (
    f"{'N':>4} {'layout':>14} {'late max':>9} {'late med':>9} {'on sched':>9} {'flying':>7}"
    f" {'acc p50':>8} {'acc p99':>8} {'use p50':>8} {'use p99':>8} {'use max':>8}"
    f" {'cpu busy':>9} {'arena':>6} {'load1':>6}  ok"
)


def fmt(r: dict) -> str:
    layout = f"{r['procs']}x{r['k']}/proc"
    return (
        f"{r['n']:>4} {layout:>14} {100 * r['late_max']:>8.2f}% {100 * r['late_med']:>8.2f}%"
        f" {r['on_schedule']:>4}/{r['n']:<4} {r['flying']:>3}/{r['n']:<3}"
        f" {r['acc_p50']:>6.2f}ms {r['acc_p99']:>6.2f}ms"
        f" {r['p50']:>6.2f}ms {r['p99']:>6.2f}ms {r['lat_max']:>6.2f}ms"
        f" {r['cpu_busy']:>8.0f}% {r['cpu_arena']:>5.0f}% {r['load1']:>6.2f}"
        f"  {'yes' if r['ok'] else 'NO'}"
    )


def bare_ping(n: int = 600) -> None:
    """bench/zenoh_ping.py --one-way --router process --router-rt, printed as it prints it."""
    from bench import zenoh_ping

    zenoh_ping.main(
        ["--one-way", "-n", str(n), "--warmup", "60", "--router", "process", "--router-rt"]
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=6)
    ap.add_argument("--per-process", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--mission", default="circle", choices=("hover", "circle", "line"))
    ap.add_argument(
        "--matrix", default="", help="comma-separated N:K runs, e.g. 12:1,24:8,50:50 (one table)"
    )
    ap.add_argument(
        "--ping", action="store_true", help="first, the bare Zenoh one-way latency the same way"
    )
    a = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # a killed bench stops its fleet
    runs = (
        [tuple(int(x) for x in item.split(":")) for item in a.matrix.split(",") if item]
        if a.matrix
        else [(a.vehicles, a.per_process)]
    )
    print(
        f"{os.cpu_count()} cores, {a.seconds:.0f} s per run, mission {a.mission};"
        f" ok = every vehicle < {100 * LATE_OK:.0f} % late steps and in offboard flight,"
        f" cmd latency p99 < {P99_OK_MS:.0f} ms; cpu busy = whole machine (% of all cores),"
        f" arena = these processes",
        flush=True,
    )
    if a.ping:
        bare_ping()
    print(HEADER, flush=True)
    rows = []
    for n, k in runs:
        r = run_one(n, max(1, k), a.seconds, a.mission, verbose=len(runs) == 1)
        rows.append(r)
        print(fmt(r), flush=True)
    best: dict[str, int] = {}
    for r in rows:
        key = (
            "1 per process"
            if r["k"] == 1
            else ("all in one" if r["procs"] == 1 else "K per process")
        )
        if r["ok"]:
            best[key] = max(best.get(key, 0), r["n"])
    if len(rows) > 1:
        for key, n in best.items():
            print(f"largest N meeting the target, {key}: {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
