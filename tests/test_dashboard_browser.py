"""End to end in headless Chromium: the real live fleet on loopback, `arena dashboard`, clicks.

Router, mocap, the ground station (hover mission) and two vehicle processes, each an `arena`
process of its own on a free loopback port, as `arena up --vehicles 2 --mission hover` starts
them; `arena dashboard --connect ... --port Q` serves the page; Playwright drives Debian's
chromium. The test

1. selects v02 from the vehicle list, v01 by clicking it in the 3D scene, then v02 from the list
   again (each a change of selection, so no step passes on the dashboard's initial choice),
2. kills v02 from the page: its liveliness token goes (seen by the test's own liveliness
   subscriber) and the page's fleet row and banner say it is lost, not its last phase,
3. clicks "Occlude" for v01: v01's own telemetry (the test's Zenoh subscriber) shows it in the
   emergency hover, and the dashboard's state for it turns red within 1 s of the vehicle's entry,
4. saves the screenshot (test-artifacts/dashboard.png; with ARENA_UPDATE_DOCS=1 also
   docs/dashboard.png, README's picture: a plain test run leaves the tree clean),
5. clears the fault from the page: v01 is back under offboard control and its row blue.

Waiting. Nothing here sleeps for a fixed time or retries: every step waits for the condition it
needs (a phase in telemetry, a liveliness change, an attribute the dashboard writes into the DOM,
the last checked in the page on every DOM mutation). Their deadlines are generous (tens of
seconds) because they only bound a hang: on a loaded 2-core machine a starved vehicle process,
the software-rendered WebGL page and the test all share two cores.

The one timing claim, "turns red within 1 s", is measured on clocks that load does not distort,
not in the browser. Its start is v01's own transition into the emergency hover (the firmware's
transition log, in the vehicle's clock), mapped to the machine-wide CLOCK_MONOTONIC by the least
(receive time - vehicle time) over v01's telemetry after the entry, received in a Zenoh callback
(an upper bound of the vehicle's clock offset, so the entry is if anything placed late by a few ms;
a step the vehicle ran late is placed early by up to its 20 ms re-anchoring limit, which only adds
to the measured delay). Its end is the dashboard's own record of the change, ``data-since`` of the
red row: the render loop's time.monotonic() when it drained that telemetry and, in the same frame,
sent the row to the browser. When the browser then paints the row is up to Chromium's share of the
CPU (seconds, under load) and is reported, not asserted. Because the fault holds until cleared, a
fleet stumble (a starved vehicle's command timeout) cannot end the emergency early: the entry taken
is the last one into the emergency hover before the red row's time.

Selecting by a click in the 3D scene: the test clicks where v01 is drawn (its position
projected through the dashboard's initial camera onto the page's canvas), once v01 has settled at
its hover point and a screenshot of that spot holds its blue (under load the fleet table is up
seconds before the software-rendered scene's first frame), and waits for the page to name v01
selected. The scene keeps its nodes (a node removed and re-added between pointer-down and
pointer-up loses the click in viser 1.1.1) and picks the vehicle on the server from the click's
ray, so a click on a vehicle is one selection, whatever else the fleet does meanwhile.
"""

from __future__ import annotations

import io
import os
import shutil
import time
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from playwright import sync_api as playwright_api

from dashboard.scene import CAMERA_FOV_DEG, CAMERA_LOOK_AT, CAMERA_POSITION
from tests.live_helpers import LiveArena, free_port

pytestmark = [pytest.mark.browser, pytest.mark.live]  # Chromium, and the live fleet it shows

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
VIEWPORT = {"width": 1440, "height": 900}
DEADLINE = 120.0  # s: the longest one condition may take before the test gives up (a hang)


class Watcher:
    """The test's own view of the fleet (not the dashboard's): telemetry with its receive times
    and the vehicles' liveliness tokens."""

    def __init__(self, endpoint: str, credential=None):
        import zenoh

        from channels import keys
        from channels import session as zs

        self.session = zs.open_session("client", connect=[endpoint], credential=credential)
        self._inbox: deque[tuple[float, bytes]] = deque()
        # a callback, so each telemetry sample is stamped when Zenoh hands it over, whatever the
        # test's main thread is doing
        self.sub = self.session.declare_subscriber(
            keys.telemetry("fma", "*"),
            lambda s: self._inbox.append((time.monotonic(), s.payload.to_bytes())),
        )
        self.alive_sub = self.session.liveliness().declare_subscriber(
            keys.alive("fma", "vehicle", "*"), zenoh.handlers.FifoChannel(256), history=True
        )
        self.alive: set[str] = set()
        self.tel: dict = {}  # id -> last Telemetry
        self.since: dict[str, float] = {}  # id -> receive time of the first sample in its phase
        self.clock: dict[str, deque] = {}  # id -> (receive monotonic, vehicle t)
        self.transitions: dict[str, dict] = {}  # id -> {(t, src, dst, reason): Transition}

    def poll(self) -> None:
        import zenoh

        from channels import keys
        from channels import messages as msg

        while self._inbox:
            rx, payload = self._inbox.popleft()
            try:
                t = msg.decode(payload, msg.Telemetry)
            except msg.RejectedMessage:
                continue
            old = self.tel.get(t.id)
            if old is None or old.phase != t.phase:
                self.since[t.id] = rx
            self.tel[t.id] = t
            self.clock.setdefault(t.id, deque(maxlen=3000)).append((rx, t.t))
            log = self.transitions.setdefault(t.id, {})
            for tr in t.transitions:
                log[(tr.t, tr.src, tr.dst, tr.reason)] = tr
        while (s := self.alive_sub.try_recv()) is not None:
            try:
                _, vid = keys.parse_alive(s.key_expr, "fma")
            except ValueError:
                continue
            if s.kind == zenoh.SampleKind.DELETE:
                self.alive.discard(vid)
            else:
                self.alive.add(vid)

    def steady(self, vid: str, phase: str, for_s: float) -> bool:
        t = self.tel.get(vid)
        return t is not None and t.phase == phase and time.monotonic() - self.since[vid] >= for_s

    def wait(self, cond, what: str, timeout: float = DEADLINE) -> None:
        deadline = time.monotonic() + timeout
        while True:
            self.poll()
            if cond():
                return
            if time.monotonic() > deadline:
                seen = {k: (v.phase, v.reason, round(v.z, 2)) for k, v in self.tel.items()}
                raise AssertionError(f"timed out after {timeout} s: {what}; telemetry {seen}")
            time.sleep(0.01)  # the polling interval

    def to_monotonic(self, vid: str, t_vehicle: float) -> float:
        """CLOCK_MONOTONIC of the vehicle-clock time ``t_vehicle``: the vehicle's clock offset is
        at most the least (receive - vehicle time) of its telemetry after ``t_vehicle``."""
        offs = [rx - t for rx, t in self.clock[vid] if t >= t_vehicle]
        assert offs, f"no telemetry of {vid} after t={t_vehicle}"
        return t_vehicle + min(offs)

    def close(self) -> None:
        for h in (self.alive_sub, self.sub):
            h.undeclare()
        self.session.close()


# ---- the page ---------------------------------------------------------------------------------
def vehicle_button(page, vid: str, label: str):
    """The per-vehicle fault button ``label`` in the row labelled ``vid``."""
    return page.locator(
        f"xpath=//label[normalize-space(text())='{vid}']"
        "/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
        f"//button[.//span[normalize-space(text())='{label}']]"
    )


def click(page, vid: str, label: str) -> None:
    b = vehicle_button(page, vid, label)
    b.scroll_into_view_if_needed(timeout=DEADLINE * 1e3)
    b.click(timeout=DEADLINE * 1e3)


WAIT_JS = """([kind, a, b, ms]) => new Promise(resolve => {
  const found = () => {
    if (kind === "selector") {
      const e = document.querySelector(a);
      return e ? {...e.dataset} : null;
    }
    const e = document.getElementById(a);
    return e && e.innerText.includes(b) ? {} : null;
  };
  let timer = null;
  const obs = new MutationObserver(() => {
    const r = found();
    if (r) { obs.disconnect(); clearTimeout(timer); resolve(r); }
  });
  const now = found();
  if (now) { resolve(now); return; }
  obs.observe(document.documentElement,
              {subtree: true, childList: true, attributes: true, characterData: true});
  timer = setTimeout(() => { obs.disconnect(); resolve(null); }, ms);
})"""


def wait_dom(page, selector: str, what: str) -> dict:
    """Wait for an element matching ``selector``, checked in the page on every DOM mutation (so a
    state the page shows only briefly is still seen); its data-* attributes, read in that same
    check so they belong to the state that matched."""
    r = page.evaluate(WAIT_JS, ["selector", selector, "", DEADLINE * 1e3])
    if r is None:
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "dashboard-failed.png"))
    assert r is not None, (
        f"page never showed {what} ({selector}; test-artifacts/dashboard-failed.png):\n"
        f"{fleet_text(page)}"
    )
    return r


def wait_text(page, element_id: str, text: str) -> None:
    """Wait, as :func:`wait_dom`, until element ``element_id`` contains ``text``."""
    r = page.evaluate(WAIT_JS, ["text", element_id, text, DEADLINE * 1e3])
    assert r is not None, f"#{element_id} never said {text!r}"


def row(vid: str, **attrs: str) -> str:
    return f'tr.arena-vehicle[data-vehicle="{vid}"]' + "".join(
        f'[data-{k}="{v}"]' for k, v in attrs.items()
    )


def screen_point(page, p) -> tuple[float, float]:
    """Where world point ``p`` appears on the page: projected through the dashboard's initial
    camera (dashboard.scene) onto the largest canvas."""
    boxes = [b for b in (c.bounding_box() for c in page.locator("canvas").all()) if b]
    box = max(boxes, key=lambda b: b["width"] * b["height"])
    cam, look = np.array(CAMERA_POSITION), np.array(CAMERA_LOOK_AT)
    f = (look - cam) / np.linalg.norm(look - cam)
    r = np.cross(f, (0.0, 0.0, 1.0))
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = np.asarray(p, dtype=float) - cam
    t = np.tan(np.radians(CAMERA_FOV_DEG) / 2)
    aspect = box["width"] / box["height"]
    nx, ny = (d @ r) / ((d @ f) * t * aspect), (d @ u) / ((d @ f) * t)
    return box["x"] + (nx + 1) / 2 * box["width"], box["y"] + (1 - ny) / 2 * box["height"]


def select_from_list(page, vid: str) -> None:
    """Pick ``vid`` in the Vehicle dropdown and wait for the page to name it selected."""
    page.get_by_label("Vehicle", exact=True).click()
    page.get_by_role("option", name=vid, exact=True).click()
    wait_dom(page, f'#arena-vehicle-info[data-selected="{vid}"]', f"{vid} selected")


def settled(t) -> bool:
    """Hovering still: under 5 cm/s in every axis, so where it is drawn is where it stays."""
    return t.phase == "offboard" and max(abs(t.vx), abs(t.vy), abs(t.vz)) < 0.05


def wait_drawn(page, xy: tuple[float, float], what: str, half: int = 4) -> None:
    """Wait until the page has drawn an offboard (blue) vehicle around page point ``xy``: the
    canvas has rendered the fleet through the initial camera, so a click there lands on it. Under
    load the fleet table can be up seconds before the software-rendered scene has its first frame
    or its camera."""
    x, y = round(xy[0]) - half, round(xy[1]) - half
    clip = {"x": x, "y": y, "width": 2 * half + 1, "height": 2 * half + 1}
    t0 = time.monotonic()
    while True:
        img = np.asarray(Image.open(io.BytesIO(page.screenshot(clip=clip))).convert("RGB"), int)
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        if np.any((b > r + 60) & (b > g + 40)):  # the lit (30, 100, 230), not the grey nets
            return
        if time.monotonic() - t0 > DEADLINE:
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "dashboard-undrawn.png"))
            raise AssertionError(
                f"the scene never drew {what} at {xy} (test-artifacts/dashboard-undrawn.png); "
                f"colours there: {np.unique(img.reshape(-1, 3), axis=0).tolist()[:8]}"
            )


def fleet_text(page) -> str:
    try:
        return page.locator("#arena-fleet").inner_html(timeout=5000)
    except playwright_api.Error as exc:
        return f"<no fleet table: {exc}>"


def dismiss_webgl_notice(page) -> None:
    """Close viser's "Software WebGL rendering detected" notice (headless has no GPU), if shown."""
    note = page.locator(".mantine-Notification-root", has_text="WebGL")
    if note.count():
        try:
            note.first.locator("button").first.click(timeout=5000)
        except playwright_api.Error:
            pass  # it closed by itself meanwhile


# ---- the test ---------------------------------------------------------------------------------
def test_dashboard_in_a_browser_selects_kills_occludes_and_clears(tmp_path):
    arena = LiveArena(tmp_path)
    wport = free_port()
    while wport == arena.port:
        wport = free_port()
    watcher = None
    t_start = time.monotonic()

    def mark(what: str) -> None:
        print(f"[{time.monotonic() - t_start:6.2f} s] {what}", flush=True)

    try:
        arena.start_router()
        arena.start("mocap", "mocap")
        arena.start("offboard", "offboard", "--mission", "hover")
        for vid in ("v01", "v02"):
            arena.start(vid, "vehicle", "--id", vid)
        arena.start("dashboard", "dashboard", "--port", str(wport))
        watcher = Watcher(arena.endpoint, arena.credential("observer"))
        watcher.wait(
            lambda: all(watcher.steady(v, "offboard", 0.5) for v in ("v01", "v02")),
            "both vehicles hovering under offboard control\n" + arena.logs(),
            timeout=120,
        )
        assert watcher.alive >= {"v01", "v02"}, watcher.alive
        mark("fleet hovering")

        with playwright_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                page.set_default_timeout(DEADLINE * 1e3)
                page.goto(f"http://127.0.0.1:{wport}", timeout=DEADLINE * 1e3)
                for vid in ("v01", "v02"):
                    wait_dom(page, row(vid, color="blue"), f"{vid} blue")
                dismiss_webgl_notice(page)
                mark("page shows the fleet")

                # 1. v02 from the vehicle list, then v01 by clicking it in the 3D scene, then v02
                # from the list again: each a change of the selection the page must show
                select_from_list(page, "v02")
                # where v01 is now, settled at its hover point (it may still have been climbing when
                # the page came up, and the test's view is only as fresh as its last poll)
                watcher.wait(lambda: settled(watcher.tel["v01"]), "v01 settled in its hover")
                v = watcher.tel["v01"]
                at = screen_point(page, (v.x, v.y, v.z))
                wait_drawn(page, at, "v01")
                page.mouse.click(*at)
                wait_dom(page, '#arena-vehicle-info[data-selected="v01"]', "v01 clicked")
                mark("selected v01 by a click in the scene")
                select_from_list(page, "v02")
                mark("selected v02 from the list")
                wait_text(page, "arena-vehicle-info", "firmware paper")  # its profile

                # 2. kill v02: its token goes, and the page says it is lost
                click(page, "v02", "Kill")
                watcher.wait(lambda: "v02" not in watcher.alive, "v02's liveliness token gone")
                lost = wait_dom(page, row("v02", phase="lost", lost="1"), "v02 lost")
                assert lost["color"] == "lost", lost
                state = wait_dom(page, '#arena-dashboard-state[data-banner="lost"]', "lost banner")
                assert state["lost"] == "1", state
                wait_text(page, "arena-dashboard-state", "v02 gone")
                wait_text(page, "arena-vehicle-info", "LOST: liveliness token gone")
                wait_text(page, "arena-event-log", "[dashboard] inject kill v02")
                assert "v01" in watcher.alive  # the other vehicle flies on
                mark("killed v02: the page shows it lost")

                # 3. occlude v01 until cleared (duration 0), once the dashboard has the setting
                dur = page.get_by_label("Duration (s)")
                dur.fill("0")
                dur.press("Tab")
                wait_dom(page, '#arena-active-faults[data-duration="0"]', "duration 0 taken")
                watcher.wait(lambda: watcher.steady("v01", "offboard", 1.0), "v01 steady")
                t_click_vehicle = watcher.tel["v01"].t
                click(page, "v01", "Occlude")
                mark("clicked Occlude v01")
                watcher.wait(
                    lambda: (
                        (t := watcher.tel["v01"]).phase == "emergency_hover"
                        and not t.mocap_ok
                        and t.t > t_click_vehicle
                    ),
                    "v01 in the emergency hover without mocap after the click",
                )
                red = wait_dom(page, row("v01", color="red"), "v01 red")
                t_page = time.monotonic()
                # 4. the screenshot while it is red, banner and fleet panel in view
                dismiss_webgl_notice(page)
                page.evaluate("document.getElementById('arena-dashboard-state')?.scrollIntoView()")
                ARTIFACTS.mkdir(exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / "dashboard.png"))
                t_red = float(red["since"])  # the dashboard's own clock: when it turned red
                watcher.wait(
                    lambda: watcher.clock["v01"][-1][1] > t_click_vehicle + 1.0, "more telemetry"
                )
                entries = [
                    watcher.to_monotonic("v01", tr.t)
                    for tr in watcher.transitions["v01"].values()
                    if tr.dst == "emergency_hover" and tr.t > t_click_vehicle
                ]
                entries = [t for t in entries if t <= t_red + 0.05]
                assert entries, f"no entry into the emergency hover: {watcher.transitions['v01']}"
                delay = t_red - max(entries)
                mark(
                    f"v01 emergency: dashboard red {delay * 1e3:.0f} ms after the vehicle's entry;"
                    f" the page painted it {t_page - t_red:.2f} s after that"
                )
                assert delay < 1.0, f"the dashboard turned v01 red {delay:.3f} s after its entry"
                wait_dom(page, '#arena-dashboard-state[data-banner="emergency"]', "red banner")
                wait_text(page, "arena-event-log", "[dashboard] inject occlusion v01")

                # 5. clear from the page: v01 back under offboard control, row blue
                click(page, "v01", "Clear")
                mark("clicked Clear v01")
                watcher.wait(lambda: watcher.steady("v01", "offboard", 0.3), "v01 offboard")
                wait_dom(page, row("v01", color="blue"), "v01 blue again")
                wait_text(page, "arena-event-log", "[dashboard] clear v01")
                mark("v01 offboard again, page blue")
                page.screenshot(path=str(ARTIFACTS / "dashboard-cleared.png"))
            finally:
                browser.close()
        assert (ARTIFACTS / "dashboard.png").stat().st_size > 10_000
        if os.environ.get("ARENA_UPDATE_DOCS") == "1":
            shutil.copyfile(ARTIFACTS / "dashboard.png", ROOT / "docs" / "dashboard.png")
    finally:
        if watcher is not None:
            watcher.close()
        arena.close()
