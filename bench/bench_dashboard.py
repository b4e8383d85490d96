"""The dashboard under a 50-vehicle fleet: scene update rate and CPU.

A publisher process (which is also the Zenoh router, so neither's CPU is counted here) sends
synthetic Telemetry (default 30 Hz) and Truth (default 200 Hz) for 50 vehicles flying circles, a few
of them cycling through the emergency phases. This process runs the dashboard against it (client
session, viser on a free loopback port) with a headless Chromium attached (so viser really
serialises and sends every frame), and prints the dashboard's scene update rate (target >= 20 Hz),
its per-frame work, the samples it drains per second and its CPU use.

    .venv/bin/python bench/bench_dashboard.py [--vehicles 50] [--tel-hz 30] [--truth-hz 200]
                                              [--seconds 10] [--no-browser]
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
]
PHASE_CYCLE = ("offboard", "emergency_hover", "crash_landing", "idle", "offboard")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def publisher(port: int, n: int, tel_hz: float, truth_hz: float, seconds: float) -> None:
    """Router + synthetic fleet; prints the achieved message rate on exit."""
    import signal

    from channels import keys
    from channels import messages as msg
    from channels import session as zs

    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    s = zs.open_session("router", listen=[f"tcp/127.0.0.1:{port}"])
    ids = [f"b{i:02d}" for i in range(n)]
    tel_pubs = [s.declare_publisher(keys.telemetry("fma", v)) for v in ids]
    # one vehicle process hosting all n: the batched truth the dashboard subscribes to
    tru_pub = s.declare_publisher(keys.batch("fma", ids[0], "truth"))
    print("publisher ready", flush=True)
    t0 = time.monotonic()
    next_truth = next_tel = t0
    sent = seq = 0
    while (now := time.monotonic()) - t0 < seconds and not stop:
        t = now - t0
        if now >= next_truth:
            next_truth += 1.0 / truth_hz
            rows = []
            for i in range(n):
                a = 0.4 * t + 2 * math.pi * i / n
                r = 1.0 + 3.0 * (i % 5) / 5
                qz, qw = math.sin(a / 2), math.cos(a / 2)
                rows.append((
                    r * math.cos(a), r * math.sin(a), 1.0 + (i % 7) * 0.8, qw, 0.02, 0.03, qz,
                    -0.4 * r * math.sin(a), 0.4 * r * math.cos(a), 0.0,
                ))  # fmt: skip
            tru_pub.put(msg.encode(msg.TruthBatch(seq=seq, t=t, ids=ids, rows=rows)))
            sent += n
        if now >= next_tel:
            next_tel += 1.0 / tel_hz
            for i, p in enumerate(tel_pubs):
                a = 0.4 * t + 2 * math.pi * i / n
                r = 1.0 + 3.0 * (i % 5) / 5
                # every 10th vehicle cycles through the fail-safe phases, 2 s each
                phase = PHASE_CYCLE[int(t / 2 + i) % 5] if i % 10 == 0 else "offboard"
                p.put(msg.encode(msg.Telemetry(
                    seq=seq, id=ids[i], t=t, phase=phase, reason="mocap_lost", x=r * math.cos(a),
                    y=r * math.sin(a), z=1.0 + (i % 7) * 0.8, vx=0.4 * r, vy=0.0, vz=0.0,
                    phi=0.05, theta=0.04, psi=a, cmd_age=0.012, update_age=0.06, mocap_ok=True,
                    rejected_cmd=0, rejected_update=0, rejected_decode=0, stale_cmd=0, steps=seq,
                    late_steps=0,
                )))  # fmt: skip
                sent += 1
        seq += 1
        time.sleep(max(0.0, min(next_truth, next_tel) - time.monotonic()))
    print(f"publisher sent {sent / (time.monotonic() - t0):.0f} msg/s", flush=True)
    s.close()


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicles", type=int, default=50)
    ap.add_argument("--tel-hz", type=float, default=30.0)
    ap.add_argument("--truth-hz", type=float, default=200.0)
    ap.add_argument("--rate", type=float, default=30.0, help="dashboard scene rate, Hz")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument("--screenshot", metavar="PNG", help="save the page at the end")
    ap.add_argument("--publisher", nargs=5, metavar=("PORT", "N", "TEL", "TRUTH", "S"),
                    help=argparse.SUPPRESS)  # fmt: skip
    a = ap.parse_args()
    if a.publisher:
        p = a.publisher
        publisher(int(p[0]), int(p[1]), float(p[2]), float(p[3]), float(p[4]))
        return

    from channels import session as zs
    from dashboard.app import Dashboard

    zport, wport = free_port(), free_port()
    warm = 4.0
    pub = subprocess.Popen(
        [sys.executable, __file__, "--publisher", str(zport), str(a.vehicles), str(a.tel_hz),
         str(a.truth_hz), str(a.seconds + warm + 8)],
        stdout=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    browser = pw = None
    dash = session = None
    try:
        assert pub.stdout.readline().startswith("publisher ready")
        session = zs.open_session("client", connect=[f"tcp/127.0.0.1:{zport}"])
        dash = Dashboard(session, port=wport, rate=a.rate).start()
        if not a.no_browser and os.path.exists(CHROMIUM):
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(dash.url())
            page.wait_for_selector("tr.arena-vehicle", timeout=30_000)
        time.sleep(warm)
        f0, s0, c0, w0 = dash.frames, dash.samples, cpu_s(), time.monotonic()
        fps_min = math.inf
        work = []
        while time.monotonic() - w0 < a.seconds:
            time.sleep(1.0)
            fps_min = min(fps_min, dash.fps)
            work.append(dash.work_ms)
        dt = time.monotonic() - w0
        frames, samples, cpu = dash.frames - f0, dash.samples - s0, cpu_s() - c0
        if a.screenshot and browser is not None:
            page.screenshot(path=a.screenshot)
        n_seen = len(dash.fleet.vehicles)
    finally:
        if browser is not None:
            browser.close()
        if pw is not None:
            pw.stop()
        if dash is not None:
            dash.stop()
        if session is not None:
            session.close()
        pub.terminate()
        out = pub.communicate(timeout=15)[0]
    print(
        f"fleet: {a.vehicles} vehicles (seen {n_seen}), telemetry {a.tel_hz:g} Hz, "
        f"truth {a.truth_hz:g} Hz; {out.strip().splitlines()[-1] if out.strip() else ''}"
    )
    print(f"browser attached: {browser is not None}")
    print(
        f"scene update rate: {frames / dt:.1f} Hz mean, {fps_min:.1f} Hz worst 1-s window "
        f"(target >= 20, loop set to {a.rate:g})"
    )
    print(
        f"loop work per frame: {sum(work) / len(work):.1f} ms mean, {max(work):.1f} ms max "
        f"(EMA; budget {1e3 / a.rate:.1f} ms)"
    )
    print(f"drained: {samples / dt:.0f} samples/s")
    print(
        f"dashboard process CPU: {100 * cpu / dt:.0f} % of one core "
        f"(zenoh + viser + render loop; the publisher/router and chromium not included)"
    )


if __name__ == "__main__":
    main()
