"""The dashboard under a 50-vehicle fleet: its scene update rate and CPU, and the fleet's health.

Two modes.

Synthetic (default): a publisher process (which is also the Zenoh router, so neither's CPU is
counted here) sends synthetic Telemetry (default 30 Hz) and batched Truth (default 200 Hz) for 50
vehicles flying circles, a few of them cycling through the emergency phases. This process runs the
dashboard against it (client session, viser on a free loopback port) with a headless Chromium
attached (so viser really serialises and sends every frame), and prints the dashboard's scene update
rate (target >= 20 Hz), its per-frame work, the samples it drains per second and its CPU use.

    .venv/bin/python bench/bench_dashboard.py [--vehicles 50] [--tel-hz 30] [--truth-hz 200]
                                              [--seconds 10] [--no-browser]

Live (``--live``): the dashboard must not slow the fleet, which only the
fleet can tell. The real topology of ``arena up --vehicles 50`` (router, mocap, ground station, the
vehicles packed as arena up packs them, each a process of its own) flies circles on loopback, and
the fleet's own health is measured from its telemetry, as bench/bench_fleet.py reads it, in phases:
``none`` (no dashboard), ``dashboard`` (the dashboard attached, in a process of its own as arena up
runs it; with no page on it, it takes in the fleet but draws nothing), ``browser`` (the same
plus a headless Chromium on the page), and ``none`` again (so a drift of the shared machine's
load shows). Per phase: late steps of the 800 Hz vehicle loops (max and median over vehicles, and
over all steps), command latency p50 / p99, vehicles in offboard flight, the dashboard's scene
rate and CPU, Chromium's CPU, the whole machine's busy share and load.
Phase ``record`` is ``browser`` with `arena record` running too (its CPU in ``rec cpu``).

    .venv/bin/python bench/bench_dashboard.py --live [--vehicles 50] [--seconds 15]
                                              [--phases none,dashboard,browser,record,none]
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
    # one vehicle process hosting all n: the batched telemetry and truth the dashboard reads
    tel_pub = s.declare_publisher(keys.batch("fma", ids[0], "telemetry"))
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
            tels = []
            for i in range(n):
                a = 0.4 * t + 2 * math.pi * i / n
                r = 1.0 + 3.0 * (i % 5) / 5
                # every 10th vehicle cycles through the fail-safe phases, 2 s each
                phase = PHASE_CYCLE[int(t / 2 + i) % 5] if i % 10 == 0 else "offboard"
                tels.append(msg.Telemetry(
                    seq=seq, id=ids[i], t=t, phase=phase, reason="mocap_lost", x=r * math.cos(a),
                    y=r * math.sin(a), z=1.0 + (i % 7) * 0.8, vx=0.4 * r, vy=0.0, vz=0.0,
                    phi=0.05, theta=0.04, psi=a, cmd_age=0.012, update_age=0.06, mocap_ok=True,
                    rejected_cmd=0, rejected_update=0, rejected_decode=0, stale_cmd=0, steps=seq,
                    late_steps=0,
                ))  # fmt: skip
            tel_pub.put(msg.encode(msg.TelemetryBatch(seq=seq, rows=tels)))
            sent += n
        seq += 1
        time.sleep(max(0.0, min(next_truth, next_tel) - time.monotonic()))
    print(f"publisher sent {sent / (time.monotonic() - t0):.0f} msg/s", flush=True)
    s.close()


def close(browser, pw, dash) -> None:
    """Close whichever of the browser, Playwright and the dashboard were started."""
    for obj, how in ((browser, "close"), (pw, "stop"), (dash, "stop")):
        if obj is not None:
            getattr(obj, how)()


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def serve_dashboard(zport: int, wport: int, rate: float) -> None:
    """The dashboard in a process of its own (as `arena up` runs it), printing one JSON line of its
    counters a second on stdout for the parent: frames, drained samples, CPU seconds."""
    import json
    import signal
    import threading

    from channels import session as zs
    from dashboard.app import Dashboard

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    from channels import credentials

    # a secured arena (the live mode's): its operator's credential, from the arena's state dir
    cred = None
    if os.environ.get(credentials.STATE_ENV):
        cred = credentials.load().for_role("operator", "fma")
    session = zs.open_session("client", connect=[f"tcp/127.0.0.1:{zport}"], credential=cred)
    dash = Dashboard(session, port=wport, rate=rate).start()
    print(json.dumps({"url": dash.url()}), flush=True)
    try:
        while not stop.wait(1.0):
            print(
                json.dumps(
                    {
                        "t": time.monotonic(),
                        "frames": dash.frames,
                        "samples": dash.samples,
                        "fps": dash.fps,
                        "work_ms": dash.work_ms,
                        "cpu": cpu_s(),
                        "vehicles": len(dash.fleet.vehicles),
                    }
                ),
                flush=True,
            )
    finally:
        dash.stop()
        session.close()


class DashboardChild:
    """The parent's handle on :func:`serve_dashboard`: start, latest counters, stop."""

    def __init__(self, zport: int, rate: float, env: dict | None = None):
        import json
        import threading

        self.wport = free_port()
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--serve-dashboard", str(zport), str(self.wport),
             str(rate)],
            stdout=subprocess.PIPE, text=True, start_new_session=True, env=env,
        )  # fmt: skip
        self.url = ""
        for line in self.proc.stdout:  # viser prints its own banner first
            if line.startswith('{"url"'):
                self.url = json.loads(line)["url"]
                break
        if not self.url:
            raise RuntimeError("the dashboard process exited before serving")
        self.last: dict = {}
        self._json = json
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            if line.startswith("{"):
                try:
                    self.last = self._json.loads(line)
                except ValueError:
                    pass

    def wait_vehicles(self, n: int, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.last.get("vehicles", 0) >= n:
                return True
            time.sleep(0.2)
        return False

    def stop(self) -> None:
        import signal

        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=5)


def descendants(root: int) -> list[int]:
    """PIDs below ``root`` in the process tree : Chromium's renderers and GPU process."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(d))
    out, todo = [], [root]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def fleet_health(start: dict, end: dict, history: dict, ids: list[str]) -> dict:
    """Late steps and command latency of one window, from telemetry (as bench/bench_fleet.py)."""
    import numpy as np

    lat = np.array(
        [t.cmd_latency_ms for h in history.values() for t in h if math.isfinite(t.cmd_latency_ms)]
    )
    fracs, late, steps, flying = [], 0, 0, 0
    for v in ids:
        s, e = start.get(v), end.get(v)
        if s is None or e is None:
            fracs.append(1.0)
            continue
        dl, ds = e.late_steps - s.late_steps, max(e.steps - s.steps, 1)
        fracs.append(dl / ds)
        late, steps = late + dl, steps + ds
        flying += e.phase == "offboard"
    return {
        "late_max": 100 * max(fracs),
        "late_med": 100 * float(np.median(fracs)),
        "late_all": 100 * late / max(steps, 1),
        "flying": flying,
        "p50": float(np.percentile(lat, 50)) if lat.size else math.nan,
        "p99": float(np.percentile(lat, 99)) if lat.size else math.nan,
        "lat_n": int(lat.size),
    }


LIVE_HEADER = (
    f"{'phase':>10} {'late max':>9} {'late med':>9} {'late all':>9} {'flying':>7} {'cmd p50':>8}"
    f" {'cmd p99':>8} {'scene':>7} {'dash cpu':>9} {'chrome':>7} {'rec cpu':>8} {'busy':>6}"
    f" {'arena':>6} {'load1':>6}"
)


def live(a: argparse.Namespace) -> None:
    """Fleet health with and without the dashboard (and a browser) attached; one row per phase."""
    import tempfile

    from arena.launcher import auto_per_process
    from bench.bench_fleet import _cpu_times, _proc_jiffies
    from tests.live_helpers import LiveArena

    phases = [p for p in a.phases.split(",") if p]
    bad = set(phases) - {"none", "dashboard", "browser", "record"}
    if bad:
        raise SystemExit(f"unknown phase(s): {', '.join(sorted(bad))}")
    k = auto_per_process(a.vehicles)
    arena = LiveArena(Path(tempfile.mkdtemp(prefix="bench-dashboard-")))
    dash = pw = browser = recorder = None
    hz = os.sysconf("SC_CLK_TCK")
    print(
        f"{os.cpu_count()} cores; {a.vehicles} vehicles, {-(-a.vehicles // k)} processes of <= {k}"
        f" (arena up's packing), mission circle; {a.seconds:g} s per phase; late = steps starting"
        f" > 1 period after their deadline; busy = whole machine, arena = fleet processes, both"
        f" % of all cores; dash cpu / chrome = % of one core",
        flush=True,
    )
    try:
        ids = arena.start_fleet(a.vehicles, "circle", per_process=k, truth=False, batched=True)
        t0 = time.monotonic()
        arena.wait(lambda: arena.all_flying(ids, 0.5), 120.0, "fleet flying")
        print(f"fleet airborne after {time.monotonic() - t0:.0f} s", flush=True)
        print(LIVE_HEADER, flush=True)
        fleet_pids = [p.pid for p in arena.procs.values()]
        for phase in phases:
            want_dash = phase in ("dashboard", "browser", "record")
            want_browser = phase in ("browser", "record")
            if want_dash and dash is None:
                dash = DashboardChild(arena.port, a.rate, arena.env)
                dash.wait_vehicles(a.vehicles, 30.0)
            if phase == "record" and recorder is None:
                recorder = arena.start("recorder", "record", "--out", str(arena.tmp / "r.mcap"))
            if phase != "record" and recorder is not None:
                recorder.terminate()
                recorder.wait(30)
                recorder = None
            if want_browser and browser is None:
                from playwright.sync_api import sync_playwright

                pw = sync_playwright().start()
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(dash.url)
                page.wait_for_selector("tr.arena-vehicle", timeout=60_000)
            if not want_browser and browser is not None:
                browser.close()
                pw.stop()
                browser = pw = None
            if not want_dash and dash is not None:
                dash.stop()
                dash = None
            time.sleep(a.warm)
            arena.pump()
            start = dict(arena.tel)
            arena.tel_history.clear()
            rec = [recorder.pid] if recorder is not None else []
            chrome = descendants(os.getpid()) if browser is not None else []
            chrome = [
                p
                for p in chrome
                if p not in fleet_pids and p not in rec and (dash is None or p != dash.proc.pid)
            ]
            d0 = dict(dash.last) if dash is not None else {}
            b0, a0 = _cpu_times()
            f0, c0, w0 = _proc_jiffies(fleet_pids), _proc_jiffies(chrome), time.monotonic()
            r0 = _proc_jiffies(rec)
            while time.monotonic() - w0 < a.seconds:
                time.sleep(0.5)
                arena.pump()
            b1, a1 = _cpu_times()
            f1, c1, w1 = _proc_jiffies(fleet_pids), _proc_jiffies(chrome), time.monotonic()
            r1 = _proc_jiffies(rec)
            d1 = dict(dash.last) if dash is not None else {}
            r = fleet_health(start, dict(arena.tel), arena.tel_history, ids)
            wall = w1 - w0
            if d0 and d1 and d1["t"] > d0["t"]:
                dd = d1["t"] - d0["t"]
                scene = f"{(d1['frames'] - d0['frames']) / dd:5.1f}Hz"
                dcpu = f"{100 * (d1['cpu'] - d0['cpu']) / dd:8.0f}%"
            else:
                scene, dcpu = f"{'-':>7}", f"{'-':>9}"
            ccpu = f"{100 * (c1 - c0) / hz / wall:6.0f}%" if browser is not None else f"{'-':>7}"
            rcpu = f"{100 * (r1 - r0) / hz / wall:7.0f}%" if rec else f"{'-':>8}"
            print(
                f"{phase:>10} {r['late_max']:>8.2f}% {r['late_med']:>8.2f}% {r['late_all']:>8.2f}%"
                f" {r['flying']:>3}/{len(ids):<3} {r['p50']:>6.2f}ms {r['p99']:>6.2f}ms"
                f" {scene} {dcpu} {ccpu} {rcpu} {100 * (b1 - b0) / max(a1 - a0, 1):>5.0f}%"
                f" {100 * (f1 - f0) / max(a1 - a0, 1):>5.0f}% {os.getloadavg()[0]:>6.2f}",
                flush=True,
            )
    finally:
        close(browser, pw, dash)
        arena.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vehicles", type=int, default=50)
    ap.add_argument("--tel-hz", type=float, default=30.0)
    ap.add_argument("--truth-hz", type=float, default=200.0)
    ap.add_argument("--rate", type=float, default=30.0, help="dashboard scene rate, Hz")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument(
        "--no-browser",
        action="store_true",
        help="no page on the dashboard: it then draws nothing (its intake alone is measured)",
    )
    ap.add_argument("--screenshot", metavar="PNG", help="save the page at the end")
    ap.add_argument("--live", action="store_true", help="the real fleet's health, in phases")
    ap.add_argument("--phases", default="none,dashboard,browser,none", help="with --live")
    ap.add_argument("--warm", type=float, default=4.0, help="s settling after each phase change")
    ap.add_argument("--serve-dashboard", nargs=3, metavar=("ZPORT", "WPORT", "RATE"),
                    help=argparse.SUPPRESS)  # fmt: skip
    ap.add_argument("--publisher", nargs=5, metavar=("PORT", "N", "TEL", "TRUTH", "S"),
                    help=argparse.SUPPRESS)  # fmt: skip
    a = ap.parse_args()
    if a.publisher:
        p = a.publisher
        publisher(int(p[0]), int(p[1]), float(p[2]), float(p[3]), float(p[4]))
        return
    if a.serve_dashboard:
        z, w, r = a.serve_dashboard
        serve_dashboard(int(z), int(w), float(r))
        return
    if a.live:
        live(a)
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
        close(browser, pw, dash)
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
