"""End to end in headless Chromium: the real live fleet on loopback, `arena dashboard`, a click.

`arena up --vehicles 2 --port P --no-dashboard` starts router, mocap, offboard and two vehicle
processes; `arena dashboard --connect tcp/127.0.0.1:P --port Q` serves the page; Playwright drives
Debian's chromium. The test clicks "Occlude" for v01 in the page, checks in v01's own telemetry (a
Zenoh subscriber of the test) that the vehicle enters the emergency hover, checks that the page's
fleet row for v01 turns red within 1 s of that telemetry, clears the fault from the page and checks
that v01 returns to offboard (blue). Screenshot: test-artifacts/dashboard.png.

If the live fleet is not installed in this checkout (no vehicle.process / arena.launcher), a small
fake fleet (a router thread plus a publisher that reacts to occlusions) stands in.
"""

from __future__ import annotations

import importlib.util
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
]

playwright_api = pytest.importorskip("playwright.sync_api")
pytestmark = pytest.mark.skipif(
    not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} missing (apt-get install -y chromium)"
)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.1)
    return False


def have_live_fleet() -> bool:
    try:
        return all(
            importlib.util.find_spec(m) is not None
            for m in ("arena.launcher", "arena.commands", "vehicle.process", "mocap.service")
        )
    except (ImportError, ValueError):
        return False


class Procs:
    """Child processes, each in its own process group; stop() ends every one of them."""

    def __init__(self, logdir: Path):
        self.logdir = logdir
        self.procs: list[tuple[str, subprocess.Popen, object]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = open(self.logdir / f"{name}.log", "wb")
        p = subprocess.Popen(
            [sys.executable, "-m", "arena.cli", *args],
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.procs.append((name, p, log))
        return p

    def log(self, name: str) -> str:
        try:
            return (self.logdir / f"{name}.log").read_text(errors="replace")[-3000:]
        except OSError:
            return ""

    def stop(self) -> None:
        for _, p, _ in reversed(self.procs):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for _, p, log in reversed(self.procs):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(timeout=5)
            log.close()
        self.procs.clear()


class FakeFleet:
    """Stand-in when the live fleet is absent: a router thread and two vehicles that go into the
    emergency hover while occluded (by the same fault API), published at 50 Hz."""

    def __init__(self, port: int, ids=("v01", "v02")):
        from channels import session as zs

        self._router_thread, self._router_stop = zs.start_router_thread(f"tcp/127.0.0.1:{port}")
        self.session = zs.open_session("client", connect=[f"tcp/127.0.0.1:{port}"])
        self.ids = ids
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from arena import faults
        from channels import keys
        from channels import messages as msg

        board = faults.FaultBoard(self.session, "fma", serve=True, fetch=False)
        pubs = {
            v: (
                self.session.declare_publisher(keys.telemetry("fma", v)),
                self.session.declare_publisher(keys.truth("fma", v)),
            )
            for v in self.ids
        }
        t0, k = time.monotonic(), 0
        while not self._stop.wait(0.02):
            board.poll()
            t = time.monotonic() - t0
            for i, (v, (pt, pr)) in enumerate(pubs.items()):
                occluded = board.table.any("occlude", v)
                phase = "emergency_hover" if occluded else "offboard"
                a = 0.5 * t + 2 * i
                x, y, z = -3 + 0.6 * math.cos(a), -3 + 2 * i + 0.6 * math.sin(a), 1.0
                pt.put(
                    msg.encode(
                        msg.Telemetry(
                            seq=k,
                            id=v,
                            t=t,
                            phase=phase,
                            reason="mocap_lost" if occluded else "none",
                            x=x,
                            y=y,
                            z=z,
                            vx=0.3,
                            vy=0.0,
                            vz=0.0,
                            phi=0.0,
                            theta=0.0,
                            psi=0.0,
                            cmd_age=0.01,
                            update_age=0.05,
                            mocap_ok=not occluded,
                            rejected_cmd=0,
                            rejected_update=0,
                            rejected_decode=0,
                            stale_cmd=0,
                            steps=k,
                            late_steps=0,
                        )
                    )
                )
                pr.put(
                    msg.encode(
                        msg.Truth(seq=k, t=t, x=x, y=y, z=z, qw=1.0, qx=0.0, qy=0.0, qz=0.0, vx=0.3)
                    )
                )
            k += 1
        board.close()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.session.close()
        self._router_stop.set()
        self._router_thread.join(timeout=5)


class Watcher:
    """The test's own view of the vehicles' telemetry (not the dashboard's)."""

    def __init__(self, port: int):
        import zenoh

        from channels import keys
        from channels import session as zs

        self.session = zs.open_session("client", connect=[f"tcp/127.0.0.1:{port}"])
        self.sub = self.session.declare_subscriber(
            keys.vehicle("fma", "*", "telemetry"), zenoh.handlers.RingChannel(4096)
        )
        self.truth_sub = self.session.declare_subscriber(
            keys.vehicle("fma", "*", "truth"), zenoh.handlers.RingChannel(256)
        )
        self.truth: dict[str, tuple[float, float, float]] = {}
        self.phase: dict[str, str] = {}
        self.since: dict[str, float] = {}  # monotonic time the current phase was first seen
        self.history: dict[
            str, list
        ] = {}  # id -> [(rx monotonic, phase, reason, seq, vehicle t, rx wall)]

    def poll(self) -> None:
        from channels import keys
        from channels import messages as msg

        while (s := self.truth_sub.try_recv()) is not None:
            try:
                vid, _ = keys.parse(s.key_expr)
                t = msg.decode(s.payload.to_bytes(), msg.Truth)
            except (ValueError, msg.RejectedMessage):
                continue
            self.truth[vid] = (t.x, t.y, t.z)

        while (s := self.sub.try_recv()) is not None:
            try:
                t = msg.decode(s.payload.to_bytes(), msg.Telemetry)
            except msg.RejectedMessage:
                continue
            if self.phase.get(t.id) != t.phase:
                self.phase[t.id] = t.phase
                self.since[t.id] = time.monotonic()
                h = self.history.setdefault(t.id, [])
                h.append((self.since[t.id], t.phase, t.reason, t.seq, t.t, time.time()))
                del h[:-20]

    def steady(self, vid: str, phase: str, for_s: float) -> bool:
        return self.phase.get(vid) == phase and time.monotonic() - self.since[vid] >= for_s

    def wait(self, cond, timeout: float, step: float = 0.01) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll()
            if cond():
                return True
            time.sleep(step)
        return False

    def close(self) -> None:
        self.truth_sub.undeclare()
        self.sub.undeclare()
        self.session.close()


def vehicle_button(page, vid: str, label: str):
    """The per-vehicle fault button ``label`` in the row labelled ``vid``."""
    return page.locator(
        f"xpath=//label[normalize-space(text())='{vid}']"
        "/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
        f"//button[.//span[normalize-space(text())='{label}']]"
    )


def row_attr(page, vid: str, attr: str) -> str | None:
    loc = page.locator(f'tr.arena-vehicle[data-vehicle="{vid}"]')
    try:
        return loc.get_attribute(attr, timeout=1000) if loc.count() else None
    except playwright_api.Error:
        return None


def dismiss_webgl_notice(page) -> None:
    """Close viser's "Software WebGL rendering detected" notice (headless has no GPU)."""
    note = page.locator(".mantine-Notification-root", has_text="WebGL")
    try:
        if note.count():
            note.first.locator("button").first.click(timeout=1000)
    except playwright_api.Error:
        pass  # it may have closed by itself


def fleet_text(page) -> str:
    try:
        return page.locator("#arena-fleet").inner_html(timeout=1000)
    except playwright_api.Error as exc:
        return f"<no fleet table: {exc}>"


def wait_page(page, cond, timeout: float, step: float = 0.02) -> float | None:
    """Poll ``cond()`` against the page; the monotonic time it first held, or None."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return time.monotonic()
        time.sleep(step)
    return None


VIEWPORT = {"width": 1440, "height": 900}
RED_OBSERVER = """() => {
  window.__arenaRedAt = null;
  const sel = 'tr.arena-vehicle[data-vehicle="v01"][data-color="red"]';
  const obs = new MutationObserver(() => {
    if (window.__arenaRedAt === null && document.querySelector(sel)) {
      window.__arenaRedAt = Date.now();
      obs.disconnect();
    }
  });
  obs.observe(document.body, {subtree: true, childList: true, attributes: true});
}"""


def project(p) -> tuple[float, float]:
    """Screen pixel of world point ``p`` through the dashboard's initial camera (pinhole)."""
    import numpy as np

    from dashboard.scene import CAMERA_FOV_DEG, CAMERA_LOOK_AT, CAMERA_POSITION

    c, look = np.array(CAMERA_POSITION), np.array(CAMERA_LOOK_AT)
    f = (look - c) / np.linalg.norm(look - c)
    r = np.cross(f, (0.0, 0.0, 1.0))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = np.asarray(p, dtype=float) - c
    x, y, z = d @ r, d @ u, d @ f
    w, h = VIEWPORT["width"], VIEWPORT["height"]
    th = math.tan(math.radians(CAMERA_FOV_DEG) / 2)
    return w / 2 + (x / z) / (th * w / h) * w / 2, h / 2 - (y / z) / th * h / 2


def click_select(page, watcher: Watcher, vid: str, tries: int = 8) -> bool:
    """Click vehicle ``vid`` in the 3D scene (at its projected true position); True once the
    vehicle panel shows it selected."""
    sel = f'#arena-vehicle-info[data-selected="{vid}"]'
    for _ in range(tries):
        watcher.poll()
        if vid not in watcher.truth:
            time.sleep(0.1)
            continue
        x, y = project(watcher.truth[vid])
        page.mouse.click(x, y)
        try:
            page.wait_for_selector(sel, timeout=1500)
            return True
        except playwright_api.TimeoutError:
            pass
    return False


def occlude_and_clear(page, watcher: Watcher, mark, attempt: int) -> bool:
    """Occlude v01 from the page, check red, clear from the page, check blue.

    False when the vehicle did not stay in its emergency hover for a second (a fleet stumble);
    assertion errors for anything the dashboard gets wrong.
    """

    # v01 flying steadily and shown blue: wait for a calm moment rather than click into a transient
    def calm() -> bool:
        watcher.poll()
        return watcher.steady("v01", "offboard", 1.0) and (
            row_attr(page, "v01", "data-color") == "blue"
        )

    assert wait_page(page, calm, 90), (
        f"v01 not steady/blue: {fleet_text(page)} / {watcher.history.get('v01')}"
    )
    # record, inside the page, the wall-clock time the v01 row first turns red
    page.evaluate(RED_OBSERVER)
    occlude = vehicle_button(page, "v01", "Occlude")
    occlude.scroll_into_view_if_needed()
    t_click = time.monotonic()
    occlude.click()
    mark(f"attempt {attempt}: clicked Occlude v01")

    # the vehicle itself enters the emergency hover (its own telemetry) ...
    def changed():
        for h in watcher.history.get("v01", []):
            if h[0] >= t_click - 0.05 and h[1] != "offboard":
                return h
        return None

    assert watcher.wait(lambda: changed() is not None, timeout=10), (
        f"v01 did not leave offboard after the click: {watcher.history.get('v01')}"
    )
    entry = changed()
    if entry[1] != "emergency_hover":  # e.g. a starved vehicle landing itself: not our doing
        mark(f"attempt {attempt}: fleet went {entry[1]} ({entry[2]}) instead of emergency")
        vehicle_button(page, "v01", "Clear").click()
        return False
    t_emergency = entry[0]
    # ... and the dashboard shows it red within 1 s of that telemetry
    red = True
    try:  # polled inside the page, so the measurement adds little of its own
        page.wait_for_selector(
            'tr.arena-vehicle[data-vehicle="v01"][data-color="red"]', timeout=3000
        )
    except playwright_api.TimeoutError:
        red = False
    t_red = time.monotonic()
    red_wall = page.evaluate("window.__arenaRedAt")
    if red_wall:  # the DOM change itself, without Playwright's polling delay
        t_red = min(t_red, entry[0] + (red_wall / 1000.0 - entry[5]))
    watcher.poll()
    # how long (vehicle clock) it stayed in the emergency hover
    left = [h for h in watcher.history.get("v01", []) if h[4] > entry[4] and h[1] != entry[1]]
    held = left[0][4] - entry[4] if left else math.inf
    if (not red or t_red - t_emergency >= 1.0) and held < 1.0:
        # it left the emergency within a second (vehicle time): a fleet stumble, not ours
        mark(f"attempt {attempt}: fleet left emergency after {held:.3f} s: {left[:4]}")
        vehicle_button(page, "v01", "Clear").click()
        return False
    assert red, f"dashboard never showed v01 red: {fleet_text(page)}"
    since = float(row_attr(page, "v01", "data-since") or "nan")
    mark(
        f"telemetry emergency {t_emergency - t_click:.3f} s after the click; dashboard state "
        f"{since - t_emergency:+.3f} s later; page red {t_red - t_emergency:+.3f} s later"
    )
    assert t_red - t_emergency < 1.0, f"red after {t_red - t_emergency:.2f} s"
    banner = page.locator("#arena-dashboard-state").get_attribute("data-banner")
    assert banner in ("emergency", "recent"), banner
    assert "[dashboard] inject occlude v01" in page.locator("#arena-event-log").inner_text()

    # screenshot with the banner and the fleet panel in view
    dismiss_webgl_notice(page)
    page.evaluate("document.getElementById('arena-dashboard-state')?.scrollIntoView()")
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "dashboard.png"))

    # clear from the page: the vehicle is back under offboard control, row blue
    clear = vehicle_button(page, "v01", "Clear")
    clear.scroll_into_view_if_needed()
    clear.click()
    mark("clicked Clear v01")
    assert watcher.wait(lambda: watcher.steady("v01", "offboard", 0.3), timeout=30), (
        f"v01 did not return to offboard: {watcher.history.get('v01')}"
    )
    assert wait_page(page, lambda: row_attr(page, "v01", "data-color") == "blue", 5), fleet_text(
        page
    )
    assert wait_page(
        page, lambda: "[dashboard] clear" in page.locator("#arena-event-log").inner_text(), 3
    )
    mark("v01 offboard again, page blue")
    page.evaluate("document.getElementById('arena-dashboard-state')?.scrollIntoView()")
    page.screenshot(path=str(ARTIFACTS / "dashboard-cleared.png"))
    return True


def test_occlude_from_the_page_turns_the_vehicle_red_then_blue(tmp_path):
    zport, wport = free_port(), free_port()
    while wport == zport:
        wport = free_port()
    procs = Procs(tmp_path)
    fake = None
    watcher = None
    live = have_live_fleet()
    t_start = time.monotonic()

    def mark(what: str) -> None:
        print(f"[{time.monotonic() - t_start:6.2f} s] {what}", flush=True)

    try:
        if live:
            procs.start("up", "up", "--vehicles", "2", "--port", str(zport), "--no-dashboard")
            assert wait_port(zport, 20), "router did not open its port\n" + procs.log("up")
        else:
            fake = FakeFleet(zport)
        procs.start(
            "dashboard",
            "dashboard",
            "--connect",
            f"tcp/127.0.0.1:{zport}",
            "--port",
            str(wport),
        )
        assert wait_port(wport, 30), "dashboard did not serve\n" + procs.log("dashboard")
        watcher = Watcher(zport)
        # the fleet flies: both vehicles under offboard control
        flying = watcher.wait(
            lambda: all(watcher.steady(v, "offboard", 0.5) for v in ("v01", "v02")), timeout=90
        )
        assert flying, f"fleet not flying: {watcher.history}\n{procs.log('up')}"
        mark(f"fleet flying ({'live' if live else 'fake'})")

        with playwright_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.goto(f"http://127.0.0.1:{wport}")
                page.wait_for_selector('tr.arena-vehicle[data-vehicle="v01"]', timeout=30_000)
                page.wait_for_selector('tr.arena-vehicle[data-vehicle="v02"]', timeout=30_000)
                dismiss_webgl_notice(page)
                # select v02 by clicking it in the 3D scene (viser on_click, instance index)
                assert click_select(page, watcher, "v02"), "clicking v02 did not select it"
                mark("selected v02 by a click in the scene")
                dur = page.get_by_label("Duration (s)")
                dur.fill("30")  # hold the occlusion until we clear it
                dur.press("Tab")
                mark("page shows the fleet")
                # On a loaded 2-core machine the live fleet itself can stumble (a starved vehicle
                # process catches up in a burst and passes through emergency in milliseconds);
                # such an attempt proves nothing about the dashboard, so it is retried.
                for attempt in range(4):
                    if occlude_and_clear(page, watcher, mark, attempt):
                        break
                else:
                    pytest.fail(f"the fleet never held an emergency: {watcher.history.get('v01')}")
            finally:
                browser.close()
        assert (ARTIFACTS / "dashboard.png").stat().st_size > 10_000
        docs = ROOT / "docs"
        if live and docs.is_dir() is False:
            docs.mkdir(exist_ok=True)
        if live:
            shutil.copyfile(ARTIFACTS / "dashboard.png", docs / "dashboard.png")
    finally:
        if watcher is not None:
            watcher.close()
        procs.stop()
        if fake is not None:
            fake.stop()
