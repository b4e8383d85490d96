"""Command latency against the ground station's bursts: how many commands leave in one pacer tick,
and whether the latency tail belongs to the commands late in a burst.

For each N:K run (bench/bench_fleet.py's fleet: router, mocap, ground station, N vehicles K per
process, circles) it first listens to the ground station's command batches itself (as the
recorder role may) for ``--probe`` seconds, each row one command, and groups the commands by their
``sent_ns`` (the ground station stamps each batch with time.time_ns() just before encoding and
putting it; commands less than 1 ms apart left in the same 2 ms pacer tick: one burst). That
gives the commands per tick, how long a burst takes to put (first
to last ``sent_ns``), and each vehicle's position in its burst (its most frequent one; "positions
stable" says how often a vehicle held it). The listener runs on Zenoh threads at the fleet's Zenoh
priority in an otherwise idle process, so its own publish -> receive, p50 / p99, is the transport's
share (ground station, router, a receiving network thread) without a vehicle process's 800 Hz loop
and GIL, next to the vehicles' ``cmd_accept_ms`` over the same seconds. It also notes when the state
updates (10 Hz per vehicle, put by the ground station just before a tick's commands) arrive, and
splits its command latency by the updates that arrived with the tick's commands.

Then it stops listening (so the router fans each command out to the vehicle only) and, for
``--seconds``, collects telemetry: ``cmd_accept_ms`` (publish -> accepted in the subscriber
callback) and ``cmd_latency_ms`` (publish -> end of the first step that used it), p50 / p99 over
all samples and per burst position. The load average, the machine's CPU busy share and this
fleet's own share (other work on the machine is the difference) are printed with each row.

    .venv/bin/python bench/cmd_latency_breakdown.py --matrix 1:1,12:1,12:12,50:13 --seconds 15
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from bench.bench_fleet import cpu_window  # noqa: E402
from channels import keys  # noqa: E402
from channels import messages as msg  # noqa: E402
from channels.runtime import realtime, rt_priority  # noqa: E402
from tests.live_helpers import LiveArena  # noqa: E402

BURST_GAP_NS = 1_000_000  # commands closer than this left in the same 2 ms tick
POS_BINS = ((0, 0), (1, 3), (4, 7), (8, 15), (16, 31), (32, 1 << 30))


def pct(a, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else math.nan


def probe(arena: LiveArena, seconds: float) -> dict:
    """Listen to the command keys: bursts (commands per tick) and each vehicle's position; and to
    the state-update keys (their arrival times only): the updates that arrive with a tick's
    commands, and this listener's command latency with and without them."""
    got: list[tuple[str, int, int]] = []  # (vid, sent_ns, received ns)
    upd_rx: list[int] = []

    def on(sample) -> None:
        try:
            b = msg.decode(sample.payload.to_bytes(), msg.CommandBatch)
        except msg.RejectedMessage:
            return
        now = time.time_ns()
        got.extend((vid, b.sent_ns, now) for vid in b.ids)

    def on_upd(sample) -> None:
        upd_rx.append(time.time_ns())

    listener = arena.session_as("recorder")  # may read commands and updates, never leases
    sub = listener.declare_subscriber(
        keys.batch(arena.arena, "*", "cmd"), zenoh.handlers.Callback(on, indirect=False)
    )
    usub = listener.declare_subscriber(
        keys.batch(arena.arena, "*", "update"), zenoh.handlers.Callback(on_upd, indirect=False)
    )
    time.sleep(seconds)
    sub.undeclare()
    usub.undeclare()
    time.sleep(0.2)
    got.sort(key=lambda r: r[1])
    bursts: list[list[tuple[str, int, int]]] = []
    for r in got:
        if bursts and r[1] - bursts[-1][-1][1] < BURST_GAP_NS:
            bursts[-1].append(r)
        else:
            bursts.append([r])
    sizes = np.array([len(b) for b in bursts])
    spans = np.array([(b[-1][1] - b[0][1]) / 1e6 for b in bursts])
    gaps = np.array([(b[j][1] - b[j - 1][1]) / 1e3 for b in bursts for j in range(1, len(b))])
    positions: dict[str, Counter] = defaultdict(Counter)
    for b in bursts:
        for j, (vid, _, _) in enumerate(b):
            positions[vid][j] += 1
    pos = {v: c.most_common(1)[0][0] for v, c in positions.items()}
    stable = sum(c.most_common(1)[0][1] for c in positions.values()) / max(len(got), 1)
    # this listener's receive (a bare decode on Zenoh's thread), per position in the burst
    rx = defaultdict(list)
    for b in bursts:
        for j, (_, s, r) in enumerate(b):
            rx[j].append((r - s) / 1e6)
    # updates arriving between a tick's first put and its last command's arrival: the ground
    # station puts a tick's state updates just before its commands
    upd = np.sort(np.array(upd_rx, dtype=np.int64))
    with_upd = defaultdict(list)
    upd_sizes = []
    for b in bursts:
        lo, hi = b[0][1] - BURST_GAP_NS, max(r for _, _, r in b)
        m = int(np.searchsorted(upd, hi, "right") - np.searchsorted(upd, lo, "left"))
        upd_sizes.append(m)
        key = "none" if m == 0 else ("1-4" if m < 5 else ">=5")
        with_upd[key] += [(r - s) / 1e6 for _, s, r in b]
    return {
        "upd_rate": len(upd_rx) / seconds,
        "upd_near_max": max(upd_sizes, default=0),
        "by_upd": {k: (len(v), pct(v, 50), pct(v, 99)) for k, v in sorted(with_upd.items())},
        "n_cmds": len(got),
        "rate": len(got) / seconds,
        "ticks": len(bursts),
        "size_mean": float(sizes.mean()) if sizes.size else math.nan,
        "size_max": int(sizes.max()) if sizes.size else 0,
        "size_p90": pct(sizes, 90),
        "span_p50": pct(spans, 50),
        "span_max": float(spans.max()) if spans.size else math.nan,
        "gap_p50_us": pct(gaps, 50),
        "pos": pos,
        "stable": stable,
        "rx_all": (
            pct([(r - s) / 1e6 for _, s, r in got], 50),
            pct([(r - s) / 1e6 for _, s, r in got], 99),
        ),
        "bench_rx_first": pct(rx.get(0, []), 50),
        "bench_rx_last": pct(rx.get(int(sizes.max()) - 1 if sizes.size else 0, []), 50),
    }


def run_one(n: int, k: int, seconds: float, probe_s: float, mission: str) -> dict:
    arena = LiveArena(Path(tempfile.mkdtemp(prefix="bench-cmdlat-")))
    row = {"n": n, "k": k, "procs": -(-n // k)}
    try:
        # this process's Zenoh threads at the fleet's Zenoh priority (SCHED_FIFO RT_PRIORITY // 2,
        # where allowed), taken just before its session opens, after the children have started
        # (they do not inherit it): the probe's listener then receives a command as a vehicle
        # process's network thread would, without an 800 Hz loop beside it
        observe = arena.observe
        arena.observe = lambda truth: (realtime(rt_priority() // 2), observe(truth))
        ids = arena.start_fleet(n, mission, per_process=k, truth=False, batched=True)
        arena.wait(lambda: arena.all_flying(ids, 0.5), 120.0, "fleet flying")
        time.sleep(2.0)  # every vehicle past its take-off ramp
        arena.pump()
        arena.tel_history.clear()
        row.update(probe(arena, probe_s))
        arena.pump()
        acc = [t.cmd_accept_ms for h in arena.tel_history.values() for t in h]
        acc = [a for a in acc if math.isfinite(a)]
        row["probe_acc"] = (pct(acc, 50), pct(acc, 99))
        arena.tel_history.clear()
        row.update(cpu_window([p.pid for p in arena.procs.values()], seconds))
        arena.pump()
        acc, use = [], []
        by_pos_acc, by_pos_use = defaultdict(list), defaultdict(list)
        for vid, hist in arena.tel_history.items():
            p = row["pos"].get(vid, -1)
            b = next((i for i, (lo, hi) in enumerate(POS_BINS) if lo <= p <= hi), -1)
            for t in hist:
                if math.isfinite(t.cmd_accept_ms):
                    acc.append(t.cmd_accept_ms)
                    by_pos_acc[b].append(t.cmd_accept_ms)
                if math.isfinite(t.cmd_latency_ms):
                    use.append(t.cmd_latency_ms)
                    by_pos_use[b].append(t.cmd_latency_ms)
        row["acc"] = (pct(acc, 50), pct(acc, 99))
        row["use"] = (pct(use, 50), pct(use, 99))
        row["samples"] = len(acc)
        row["by_pos"] = {
            b: (len(by_pos_acc[b]), pct(by_pos_acc[b], 50), pct(by_pos_acc[b], 99),
                pct(by_pos_use[b], 50), pct(by_pos_use[b], 99))
            for b in sorted(by_pos_acc)
        }  # fmt: skip
    finally:
        arena.close()
    return row


def report(r: dict) -> None:
    print(
        f"N={r['n']} ({r['procs']}x{r['k']}/proc)  load1 {r['load1']:.2f}  cpu busy"
        f" {r['cpu_busy']:.0f} % of 2 cores (this fleet {r['cpu_arena']:.0f} %)"
        f"  telemetry samples {r['samples']}",
        flush=True,
    )
    print(
        f"  ground station: {r['rate']:.0f} cmd/s in {r['ticks']} ticks; commands per tick mean"
        f" {r['size_mean']:.1f}, p90 {r['size_p90']:.0f}, max {r['size_max']};"
        f" burst put span p50 {r['span_p50']:.3f} ms,"
        f" max {r['span_max']:.3f} ms; between puts in a burst p50 {r['gap_p50_us']:.0f} us;"
        f" positions stable {100 * r['stable']:.0f} %",
        flush=True,
    )
    print(
        f"  during the probe: this listener's receive p50 {r['rx_all'][0]:.2f} p99"
        f" {r['rx_all'][1]:.2f} ms (first of a burst p50 {r['bench_rx_first']:.2f} ms, last"
        f" {r['bench_rx_last']:.2f} ms); the vehicles' accept p50 {r['probe_acc'][0]:.2f} p99"
        f" {r['probe_acc'][1]:.2f} ms",
        flush=True,
    )
    print(
        f"  state updates {r['upd_rate']:.0f}/s, up to {r['upd_near_max']} arriving with one tick's"
        " commands; this listener's command receive p50 / p99 by updates arriving with them: "
        + ", ".join(f"{k} ({c} cmds) {a:.2f} / {b:.2f} ms" for k, (c, a, b) in r["by_upd"].items()),
        flush=True,
    )
    print(
        f"  all: accept p50 {r['acc'][0]:.2f} p99 {r['acc'][1]:.2f} ms;"
        f" use p50 {r['use'][0]:.2f} p99 {r['use'][1]:.2f} ms",
        flush=True,
    )
    for b, (cnt, a50, a99, u50, u99) in r["by_pos"].items():
        lo, hi = POS_BINS[b] if b >= 0 else (-1, -1)
        name = f"{lo}" if lo == hi else f"{lo}-{min(hi, r['n'] - 1)}"
        print(
            f"    burst position {name:>6}: {cnt:>5} samples  accept p50 {a50:.2f} p99 {a99:.2f}"
            f"  use p50 {u50:.2f} p99 {u99:.2f} ms",
            flush=True,
        )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--matrix", default="1:1,12:1,50:13", help="comma-separated N:K runs")
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--probe", type=float, default=3.0, help="s of listening to the commands")
    ap.add_argument("--mission", default="circle", choices=("hover", "circle", "line"))
    a = ap.parse_args(argv)
    print(f"{os.cpu_count()} cores, {a.seconds:.0f} s per run, mission {a.mission}", flush=True)
    for item in a.matrix.split(","):
        n, k = (int(x) for x in item.split(":"))
        report(run_one(n, max(1, k), a.seconds, a.probe, a.mission))
    return 0


if __name__ == "__main__":
    sys.exit(main())
