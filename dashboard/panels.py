"""The GUI panels: emergency banner, fleet table, vehicle panel (plots, transitions), fault
controls and the event log.

The fleet table is HTML whose rows carry ``data-vehicle``, ``data-phase`` and ``data-color``
attributes (and the page carries one ``#arena-dashboard-state`` element with the banner state), so a
browser test or a curious operator can read the dashboard's view of each vehicle from the DOM.
"""

from __future__ import annotations

import html
import math
import time

import numpy as np

from channels.credentials import REPLAY_PREFIX
from dashboard import state as st

REPLAY_RATES = ("0.25", "0.5", "1", "2", "4")
NO_VEHICLE = "(none)"
PLOT_RATE = 4.0  # Hz: uPlot redraws are the browser's costliest panel update
NOTIFY_COOLDOWN = 10.0  # s: at most one emergency notification per vehicle in this time
PER_VEHICLE_ACTIONS = ("Occlude", "Cmd cut", "Data cut", "Kill", "Clear")
_KIND_OF = {
    "Occlude": "occlusion",
    "Cmd cut": "command_loss",
    "Data cut": "data_loss",
    "Kill": "kill",
}  # buttons -> channels.faults kinds


def _hex(rgb) -> str:
    r, g, b = (int(c) for c in rgb)
    return f"#{r:02x}{g:02x}{b:02x}"


def _text_on(rgb) -> str:
    r, g, b = rgb
    return "#000" if 0.299 * r + 0.587 * g + 0.114 * b > 150 else "#fff"


def fleet_html(rows: list[dict]) -> str:
    """The fleet table: one row per vehicle, background colored by phase."""
    head = (
        '<tr style="text-align:left"><th>ID</th><th>phase</th>'
        '<th title="command link age">cmd</th><th title="state update age">upd</th>'
        "<th>mocap</th><th>speed</th><th>height</th></tr>"
    )
    body = []
    for r in rows:
        lost = r.get("lost", False)
        rgb = st.phase_color(st.LOST) if lost else st.STALE_COLOR if r["stale"] else None
        rgb = rgb or st.phase_color(r["phase"])
        phase = r["phase"].replace("_", " ")
        if lost:  # its last phase and link ages mean nothing now: say it is gone, and since when
            last = r.get("last_phase", "unknown").replace("_", " ")
            phase = f"LOST {st.fmt_age(r.get('lost_for', math.nan))} (was {last})"
        elif r["stale"]:
            phase += " (no telemetry)"
        mocap = {None: "–", True: "seen", False: "LOST"}[r["mocap_ok"]]
        cells = (
            ("–", "–", "–", "–", f"{st.fmt_num(r['height'], ' m', 2)} last")
            if lost
            else (
                st.fmt_age(r["cmd_age"]),
                st.fmt_age(r["update_age"]),
                mocap,
                st.fmt_num(r["speed"], " m/s", 1),
                st.fmt_num(r["height"], " m", 2),
            )
        )
        vid = html.escape(r["id"])
        body.append(
            f'<tr class="arena-vehicle" data-vehicle="{vid}" data-phase="{html.escape(r["phase"])}"'
            f' data-color="{r["color"]}" data-stale="{int(r["stale"])}" data-lost="{int(lost)}"'
            f' data-since="{r.get("phase_since", math.nan):.3f}"'
            f' style="background:{_hex(rgb)};color:{_text_on(rgb)}">'
            f"<td><b>{vid}</b></td><td>{html.escape(phase)}</td>"
            + "".join(f"<td>{html.escape(c)}</td>" for c in cells)
            + "</tr>"
        )
    if not body:
        body.append('<tr><td colspan="7"><i>waiting for telemetry…</i></td></tr>')
    return (
        '<table id="arena-fleet" style="width:100%;border-collapse:collapse;font-size:0.72em;'
        'font-family:monospace;white-space:nowrap">'
        f"{head}{''.join(body)}</table>"
    )


def banner_html(
    text: str | None,
    n_vehicles: int,
    n_emergency: int,
    recent: list[str] | None = None,
    lost: str | None = None,
    n_lost: int = 0,
) -> str:
    """The banner: red while any vehicle is in the fail-safe, violet while any is lost (both, in
    red, when both), amber for a few seconds after an emergency ended, else a quiet line."""
    state = "emergency" if text else "lost" if lost else "recent" if recent else "ok"
    attrs = (
        f'id="arena-dashboard-state" data-banner="{state}" data-vehicles="{n_vehicles}"'
        f' data-emergencies="{n_emergency}" data-lost="{n_lost}"'
    )
    if not text and lost:
        return (
            f'<div {attrs} style="padding:10px;border-radius:8px;background:{_hex(st.LOST_COLOR)};'
            "color:#fff;font-size:1.2em;font-weight:800;border:4px solid #2a0845;"
            f'text-align:center">✖ {html.escape(lost)}</div>'
        )
    if not text and recent:
        return (
            f'<div {attrs} style="padding:6px 8px;border-radius:6px;background:#ffb300;'
            'color:#000;font-weight:700">Emergency just ended: '
            f"{html.escape(', '.join(recent))}</div>"
        )
    if not text:
        return (
            f'<div {attrs} style="padding:4px 8px;border-radius:6px;background:#e8f0fe;'
            f'color:#1e3a8a;font-weight:600">Fleet nominal: {n_vehicles} vehicle(s)</div>'
        )
    return (
        f'<div {attrs} style="padding:12px;border-radius:8px;background:#d00000;color:#fff;'
        'font-size:1.35em;font-weight:800;border:4px solid #700;text-align:center">'
        f"⚠ {html.escape(text)}" + (f"<br>✖ {html.escape(lost)}" if lost else "") + "</div>"
    )


def log_html(lines: list[str]) -> str:
    if not lines:
        return "<i>no fault events yet</i>"
    items = "".join(f"<div>{html.escape(x)}</div>" for x in lines)
    return (
        '<div id="arena-event-log" style="font-family:monospace;font-size:0.75em;'
        f'max-height:14em;overflow-y:auto">{items}</div>'
    )


def transitions_html(transitions: list) -> str:
    if not transitions:
        return "<i>no transitions yet</i>"
    rows = "".join(
        f"<tr><td>{tr.t:8.3f}</td><td>{html.escape(tr.src)} → {html.escape(tr.dst)}</td>"
        f"<td>{html.escape(tr.reason)}</td></tr>"
        for tr in transitions[-12:][::-1]
    )
    return (
        '<table style="font-family:monospace;font-size:0.75em;width:100%">'
        f"<tr><th>t (s, vehicle)</th><th>transition</th><th>reason</th></tr>{rows}</table>"
    )


def faults_html(active: list, duration: float | None = None) -> str:
    """The faults in force; ``data-duration`` carries the duration field as the server has it (0:
    until cleared), so a page can tell its edit arrived before it clicks a fault button."""
    attrs = 'id="arena-active-faults"' + (
        f' data-duration="{duration:g}"' if duration is not None else ""
    )
    if not active:
        return f"<div {attrs}><i>no active faults</i></div>"
    now = time.time()
    items = []
    for f in active:
        left = "until cleared" if math.isinf(f.duration) else f"{f.t + f.duration - now:.1f} s left"
        items.append(
            f"<div>{html.escape(f.kind)} {html.escape(f.target or 'all')} "
            f"[{html.escape(f.source)}] {left}</div>"
        )
    return (
        f'<div {attrs} style="font-family:monospace;font-size:0.75em">' + "".join(items) + "</div>"
    )


class Panels:
    """Builds the GUI once; :meth:`update` refreshes it from the fleet state (render thread)."""

    def __init__(self, server, dash):
        import viser.uplot as up

        self.server = server
        self.dash = dash
        gui = server.gui
        self._up = up
        self._last: dict[str, object] = {}
        self._emergency_ids: set[str] = set()
        self._lost_ids: set[str] = set()
        self._notified: dict[str, float] = {}
        self._plot_t = -math.inf
        self._vehicle_groups: dict[str, object] = {}

        self.banner = gui.add_html(banner_html(None, 0, 0), order=0)
        self.status = gui.add_markdown("", order=1)

        self.f_fleet = gui.add_folder("Fleet", order=10)
        with self.f_fleet:
            self.fleet = gui.add_html(fleet_html([]))

        self.f_vehicle = gui.add_folder("Vehicle", order=20)
        with self.f_vehicle:
            self.dropdown = gui.add_dropdown("Vehicle", (NO_VEHICLE,), initial_value=NO_VEHICLE)
            self.ghost = gui.add_checkbox("Ghost at onboard estimate", False)
            self.trails = gui.add_checkbox("Trails", True)
            self.vinfo = gui.add_html("<i>click a vehicle or choose one above</i>")
            empty = (np.zeros(2), np.full(2, np.nan), np.full(2, np.nan))
            self.speed_plot = gui.add_uplot(
                empty,
                (
                    up.Series(label="t (s)"),
                    up.Series(label="speed truth", stroke="#1e64e6", width=2),
                    up.Series(label="speed est.", stroke="#e67e22", width=2, dash=[6, 4]),
                ),
                title="Speed (m/s)",
                scales={"x": up.Scale(time=False, auto=True), "y": up.Scale(auto=True)},
                aspect=2.0,
            )
            self.att_plot = gui.add_uplot(
                (np.zeros(2), *(np.full(2, np.nan) for _ in range(4))),
                (
                    up.Series(label="t (s)"),
                    up.Series(label="roll truth", stroke="#1e64e6", width=2),
                    up.Series(label="roll est.", stroke="#1e64e6", width=1, dash=[6, 4]),
                    up.Series(label="pitch truth", stroke="#c0392b", width=2),
                    up.Series(label="pitch est.", stroke="#c0392b", width=1, dash=[6, 4]),
                ),
                title="Roll and pitch (deg)",
                scales={"x": up.Scale(time=False, auto=True), "y": up.Scale(auto=True)},
                aspect=2.0,
            )
            gui.add_markdown("**Transitions** (newest first)")
            self.trans = gui.add_html(transitions_html([]))

        self.f_faults = gui.add_folder("Fault injection", order=30)
        with self.f_faults:
            self.duration = gui.add_number(
                "Duration (s)",
                3.0,
                min=0.0,
                max=3600.0,
                step=0.5,
                hint="how long each injected fault holds; 0 = until cleared (kill always holds)",
            )
            gui.add_markdown("**Fleet-wide**")
            self.fleet_buttons = gui.add_button_group(
                "Fleet", ("Mocap outage", "Mocap crash", "Occlude all", "Clear all")
            )
            self.fleet_buttons.on_click(self._on_fleet_button)
            gui.add_markdown("**Per vehicle**: occlude mocap, cut command / data link, kill")
            self.per_vehicle = gui.add_folder("Vehicles", expand_by_default=True)
            gui.add_markdown("**Active faults**")
            self.active = gui.add_html(faults_html([]))

        self.replay_bar = None
        if dash.arena.startswith(REPLAY_PREFIX):
            self._replay_bar(gui)

        self.f_log = gui.add_folder("Event log", order=40)
        with self.f_log:
            self.log = gui.add_html(log_html([]))

        @self.dropdown.on_update
        def _(_ev) -> None:
            v = self.dropdown.value
            if v != NO_VEHICLE and v != self.dash.selected:
                self.dash.select(v)

        @self.ghost.on_update
        def _(_ev) -> None:  # scene handles are touched by the render thread only
            on = bool(self.ghost.value)
            self.dash.run_soon(lambda: self.dash.scene.set_ghosts(on))

        @self.trails.on_update
        def _(_ev) -> None:
            on = bool(self.trails.value)
            self.dash.run_soon(lambda: self.dash.scene.set_trails(on))

    # ---- callbacks (viser threads) ------------------------------------------------------------
    def _dur(self) -> float | None:
        d = float(self.duration.value or 0.0)
        return d if d > 0 else None

    def _on_fleet_button(self, ev) -> None:
        which = ev.target.value
        d = self._dur()
        if which == "Mocap outage":
            self.dash.inject("mocap_outage", "", d)
        elif which == "Mocap crash":
            self.dash.inject("mocap_crash", "", d)
        elif which == "Occlude all":
            for vid in self.dash.fleet.ids():
                self.dash.inject("occlusion", vid, d)
        elif which == "Clear all":
            self.dash.clear()

    def _on_vehicle_button(self, vid: str, which: str) -> None:
        if which == "Clear":
            self.dash.clear(target=vid)
        elif which == "Kill":  # a power failure: no duration, it holds until cleared
            self.dash.inject("kill", vid, None)
        else:
            self.dash.inject(_KIND_OF[which], vid, self._dur())

    def on_selected(self, vid: str) -> None:
        self._last.pop("sel", None)
        self._last.pop("trans", None)
        if vid in self.dropdown.options and self.dropdown.value != vid:
            self.dropdown.value = vid

    # ---- refresh (render thread) --------------------------------------------------------------
    def _set(self, key: str, handle, attr: str, value) -> None:
        """Assign only on change: every assignment is a websocket message."""
        if self._last.get(key) != value:
            self._last[key] = value
            setattr(handle, attr, value)

    def _replay_bar(self, gui) -> None:
        """Play / pause / seek / rate for the replay this arena shows (`arena replay`)."""
        self.f_replay = gui.add_folder("Replay", order=5)
        with self.f_replay:
            self.replay_info = gui.add_html('<div id="arena-replay" data-t="">waiting</div>')
            self.replay_buttons = gui.add_button_group("Replay", ("Play", "Pause"))
            self.replay_time = gui.add_slider("Time (s)", min=0.0, max=1.0, step=0.1,
                                              initial_value=0.0)  # fmt: skip
            self.replay_rate = gui.add_dropdown("Rate", REPLAY_RATES, initial_value="1")
        self.replay_bar = self.replay_time
        self._replay_set_t = 0.0  # the last time the bar itself showed

        @self.replay_buttons.on_click
        def _(ev) -> None:
            self.dash.replay_control("pause" if ev.target.value == "Pause" else "play")

        @self.replay_time.on_update
        def _(_ev) -> None:
            if abs(self.replay_time.value - self._replay_set_t) > 0.15:  # the user moved it
                self.dash.replay_control("seek", self.replay_time.value)

        @self.replay_rate.on_update
        def _(_ev) -> None:
            self.dash.replay_control("rate", float(self.replay_rate.value))

    def _update_replay(self) -> None:
        s = self.dash.replay_state
        if self.replay_bar is None or s is None:
            return
        if abs(self.replay_time.max - s.duration) > 0.05:
            self.replay_time.max = round(max(s.duration, 0.1), 1)
        self._replay_set_t = round(s.t, 1)
        self.replay_time.value = self._replay_set_t
        state = "paused" if s.paused else f"playing at {s.rate:g}x"
        html_ = (
            f'<div id="arena-replay" data-t="{s.t:.1f}" data-paused="{int(s.paused)}" '
            f'data-rate="{s.rate:g}"><b>replay</b> of {html.escape(s.source)}: '
            f"{s.t:.1f} / {s.duration:.1f} s, {state}</div>"
        )
        self._set("replay", self.replay_info, "content", html_)

    def update(self, now: float) -> None:
        dash, fleet = self.dash, self.dash.fleet
        self._update_replay()
        ids = fleet.ids()
        self._sync_vehicles(ids)
        rows = fleet.rows(now)
        self._set("fleet", self.fleet, "content", fleet_html(rows))
        em = fleet.emergencies()
        text = fleet.banner(now)
        recent = fleet.recent_emergencies(now)
        lost = fleet.lost()
        lost_text = fleet.lost_banner(now)
        self._set(
            "banner",
            self.banner,
            "content",
            banner_html(text, len(ids), len(em), recent, lost_text, len(lost)),
        )
        for vid in sorted(set(em) - self._emergency_ids):
            v = fleet.vehicles[vid]
            if now - self._notified.get(vid, -math.inf) < NOTIFY_COOLDOWN:
                continue  # a flickering vehicle: the banner shows it, don't pile up toasts
            self._notified[vid] = now
            self._notify(
                f"EMERGENCY: {vid}", f"{v.phase.replace('_', ' ')} ({v.telemetry.reason})", "red"
            )
        self._emergency_ids = set(em)
        for vid in sorted(set(lost) - self._lost_ids):
            v = fleet.vehicles[vid]
            self._notify(
                f"LOST: {vid}",
                f"liveliness token gone (was {v.last_phase.replace('_', ' ')})",
                "violet",
            )
        self._lost_ids = set(lost)
        alive = ", ".join(sorted(dash.alive)) or "–"
        self._set(
            "status",
            self.status,
            "content",
            f"scene {dash.fps:.0f} Hz · {len(ids)} vehicles · alive: {alive}"
            + (f" · rejected {fleet.rejected}" if fleet.rejected else ""),
        )
        dur = float(self.duration.value or 0.0)
        self._set("active", self.active, "content", faults_html(dash.table.active(), dur))
        self._set("log", self.log, "content", log_html(fleet.log.lines(30)))
        self._update_vehicle(now)

    def _notify(self, title: str, body: str, color: str) -> None:
        for client in list(self.server.get_clients().values()):
            try:  # notifications are per client in viser 1.x
                client.add_notification(title, body, color=color, auto_close_seconds=6.0)
            except Exception:  # a client that just left
                pass

    def _sync_vehicles(self, ids: list[str]) -> None:
        if ids and tuple(ids) != tuple(o for o in self.dropdown.options if o != NO_VEHICLE):
            self.dropdown.options = tuple(ids)
            if self.dash.selected in ids:
                self.dropdown.value = self.dash.selected
            else:
                self.dash.selected = ids[0]
                self.dropdown.value = ids[0]
        gui = self.server.gui
        for vid in ids:
            if vid in self._vehicle_groups:
                continue
            with self.per_vehicle:
                g = gui.add_button_group(vid, PER_VEHICLE_ACTIONS, order=len(self._vehicle_groups))
            g.on_click(lambda ev, vid=vid: self._on_vehicle_button(vid, ev.target.value))
            self._vehicle_groups[vid] = g

    def _update_vehicle(self, now: float) -> None:
        vid = self.dash.selected
        v = self.dash.fleet.vehicles.get(vid) if vid else None
        if v is None:
            return
        r = self.dash.fleet.row(vid, now)
        tm = v.telemetry
        e = html.escape(vid)
        info = f'<div id="arena-vehicle-info" data-selected="{e}"><b>{e}</b>'
        if v.lost:  # what it last said is history: say so, and where it was
            info += (
                f" · <b>LOST</b>: liveliness token gone {st.fmt_age(r['lost_for'])} ago; last"
                f" {html.escape(v.last_phase.replace('_', ' '))} at height"
                f" {st.fmt_num(r['height'], ' m')}. It comes back when its token does."
            )
        else:
            info += (
                f" · {html.escape(r['phase'])} ({html.escape(r['reason'] or '–')})"
                f" · firmware {html.escape(tm.firmware if tm is not None else '–')}"
                f" · speed {st.fmt_num(r['speed'], ' m/s')}"
                f" · height {st.fmt_num(r['height'], ' m')}"
            )
        if tm is not None and not v.lost:
            info += (
                f"<br>steps {tm.steps} · late {tm.late_steps} · rejected cmd/upd/decode "
                f"{tm.rejected_cmd}/{tm.rejected_update}/{tm.rejected_decode} · stale cmd "
                f"{tm.stale_cmd}"
            )
        info += "</div>"
        self._set("vinfo", self.vinfo, "content", info)
        key = (vid, v.plot.version)
        if self._last.get("plot") != key and now - self._plot_t >= 1.0 / PLOT_RATE:
            self._plot_t = now
            self._last["plot"] = key
            t, sp_t, sp_e, r_t, r_e, p_t, p_e = v.plot.arrays(now)
            if len(t) >= 2:
                self.speed_plot.data = (t, sp_t, sp_e)
                self.att_plot.data = (t, r_t, r_e, p_t, p_e)
        tkey = (vid, len(v.transitions), v.transitions[-1].t if v.transitions else None)
        if self._last.get("trans") != tkey:
            self._last["trans"] = tkey
            self.trans.content = transitions_html(v.transitions)
