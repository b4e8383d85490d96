"""The dashboard process: a viser server fed by Zenoh, with fault controls.

Threads:

- Zenoh's own threads only fill channel handlers (RingChannel for telemetry/truth, FIFO for fault
  events and liveliness); no code of ours runs inside a Zenoh callback.
- The *render loop* (:meth:`Dashboard._loop`, one thread) drains those handlers into the pure
  :class:`dashboard.state.FleetState`, pushes the scene inside ``server.atomic()`` at ``rate`` Hz,
  refreshes the panels at ``panel_rate`` Hz, and runs queued GUI actions (fault injections), so the
  fleet state is only ever touched by this one thread.
- viser's callbacks (button clicks, scene clicks) only enqueue actions or set the selection.
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import time
from collections.abc import Callable

import zenoh

from channels import fault_board, faults, keys
from channels import messages as msg
from channels import session as zs
from channels.credentials import REPLAY_PREFIX
from dashboard import state as st
from dashboard.panels import Panels
from dashboard.scene import ArenaScene


class Dashboard:
    """Subscribe to one arena, serve the viser page, inject faults through :mod:`arena.faults`."""

    def __init__(
        self,
        session: zenoh.Session,
        arena: str = keys.DEFAULT_ARENA,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate: float = 30.0,
        trail_rate: float = 10.0,
        panel_rate: float = 10.0,
        verbose: bool = False,
    ):
        self.session = session
        self.arena = keys.check_id(arena, "arena")
        self.host = host
        self.port = port
        self.rate = float(rate)
        self.trail_rate = float(trail_rate)
        self.panel_rate = float(panel_rate)
        self.verbose = verbose
        self.fleet = st.FleetState()
        self.table = faults.FaultTable()
        self.alive: set[str] = set()  # "role/id" of live liveliness tokens
        self.receiver = faults.Receiver(self.arena, log=self._error)  # what it believes
        self.selected: str | None = None
        self._actions: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subs: list = []
        self.server = None
        self.scene: ArenaScene | None = None
        self.panels: Panels | None = None
        # measured: passes of the render loop, scene frames pushed (only while a browser is on
        # the page) and per second, loop work per pass, drained samples
        self.passes = 0
        self.frames = 0
        self.fps = 0.0
        self.work_ms = 0.0
        self.samples = 0
        self.errors: list[str] = []
        self.replay_state: msg.ReplayState | None = None  # the newest, in a replay arena

    # ---- lifecycle ----------------------------------------------------------------------------
    def start(self) -> Dashboard:
        import viser

        self.server = viser.ViserServer(host=self.host, port=self.port, verbose=self.verbose)
        self.port = self.server.get_port()
        self.server.gui.configure_theme(control_width="large", dark_mode=False)
        self.scene = ArenaScene(self.server, on_select=self.select)
        self.panels = Panels(self.server, self)
        s, a = self.session, self.arena
        # the vehicle processes' batched telemetry: a per-vehicle subscription would make every
        # process publish K puts more per 30 Hz tick
        self._tel = s.declare_subscriber(
            keys.batch(a, "*", "telemetry"), zenoh.handlers.RingChannel(1024)
        )
        # the vehicle processes' batched truth (one message per process per 200 Hz tick): a
        # per-vehicle truth subscription would make every process publish K puts more per tick
        self._truth = s.declare_subscriber(
            keys.batch(a, "*", "truth"), zenoh.handlers.RingChannel(1024)
        )
        self._fault = s.declare_subscriber(faults.events_key(a), zenoh.handlers.RingChannel(1024))
        try:
            self._alive = s.liveliness().declare_subscriber(
                keys.alive(a, "*", "*"), zenoh.handlers.FifoChannel(1024), history=True
            )
        except Exception:  # liveliness is informative only
            self._alive = None
        self._replay = None  # a replay arena's state, for the replay bar
        if self.arena.startswith(REPLAY_PREFIX):
            self._replay = s.declare_subscriber(
                keys.replay(a, "state"), zenoh.handlers.RingChannel(4)
            )
        self._subs = [
            h
            for h in (self._tel, self._truth, self._fault, self._alive, self._replay)
            if h is not None
        ]
        self._thread = threading.Thread(target=self._loop, name="dashboard-render", daemon=True)
        self._thread.start()
        # late joiner: ask the fault boards what is in force (off the render thread's first frame)
        self.run_soon(self._fetch_active)
        return self

    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}"

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for h in self._subs:
            try:
                h.undeclare()
            except Exception:
                pass
        self._subs = []
        if self.server is not None:
            try:
                self.server.stop()
            except Exception:
                pass

    def wait(self) -> None:
        while not self._stop.wait(0.5):
            pass

    # ---- actions (from the GUI threads; run on the render thread) -----------------------------
    def run_soon(self, fn: Callable[[], None]) -> None:
        self._actions.put(fn)

    def select(self, vid: str) -> None:
        self.selected = vid
        if self.panels is not None:
            self.panels.on_selected(vid)

    def inject(self, kind: str, target: str = "", duration: float | None = None, **kw) -> None:
        """Queue one injection through the shared fault API (source="dashboard")."""

        def go() -> None:
            try:
                f = fault_board.inject(
                    self.session, self.arena, kind, target, duration, source="dashboard", **kw
                )
            except faults.BadFault as exc:
                self._error(f"{kind} {target}: {exc}")
                return
            self.table.apply(f)
            self.fleet.log.add_event(f)

        self.run_soon(go)

    def clear(self, kind: str = "", target: str = "", fault_id: str = "") -> None:
        def go() -> None:
            try:
                c = fault_board.clear(
                    self.session, self.arena, kind, target, fault_id, source="dashboard"
                )
            except faults.BadFault as exc:
                self._error(str(exc))
                return
            self.table.apply(c)
            self.fleet.log.add_event(c)

        self.run_soon(go)

    def _error(self, text: str) -> None:
        self.errors.append(text)
        del self.errors[:-20]
        print(f"arena dashboard: {text}", file=sys.stderr)

    def _vehicle_alive(self, vid: str) -> bool:
        return f"vehicle/{vid}" in self.alive

    def _fetch_active(self) -> None:
        for f in fault_board.fetch_faults(self.session, self.arena, timeout=0.5):
            self.table.apply(f)
            self.fleet.log.add_event(f, action="active")

    # ---- the render loop ----------------------------------------------------------------------
    def replay_control(self, action: str, value: float = 0.0) -> None:
        """The replay bar: send play / pause / seek / rate to the replay of this arena."""
        ctl = msg.ReplayControl(action=action, value=max(float(value), 0.0))
        self.session.put(keys.replay(self.arena, "control"), msg.encode(ctl))

    def drain(self, now: float) -> int:
        """Move everything waiting on the Zenoh handlers into the fleet state; count samples."""
        n = 0
        fleet = self.fleet
        if self._replay is not None:
            while (s := self._replay.try_recv()) is not None:
                try:
                    self.replay_state = msg.decode(s.payload.to_bytes(), msg.ReplayState)
                except msg.RejectedMessage:
                    continue
        while (s := self._tel.try_recv()) is not None:
            n += 1
            try:
                rows = msg.decode(s.payload.to_bytes(), msg.TelemetryBatch).rows
            except msg.RejectedMessage:
                fleet.rejected += 1
                continue
            for tel in rows:
                fleet.on_telemetry(tel, now)
        # truth comes at 200 Hz per vehicle process, several per frame: only the newest batch of
        # each process is decoded (trails and plots sample at <= 20 Hz, the scene at frame rate)
        newest: dict[str, object] = {}
        while (s := self._truth.try_recv()) is not None:
            n += 1
            newest[str(s.key_expr)] = s
        for s in newest.values():
            try:
                batch = msg.decode(s.payload.to_bytes(), msg.TruthBatch)
            except msg.RejectedMessage:
                fleet.rejected += 1
                continue
            for vid, (x, y, z, qw, qx, qy, qz, vx, vy, vz) in zip(
                batch.ids, batch.rows, strict=True
            ):
                tr = msg.Truth(
                    seq=batch.seq, t=batch.t, x=x, y=y, z=z, qw=qw, qx=qx, qy=qy, qz=qz,
                    vx=vx, vy=vy, vz=vz,
                )  # fmt: skip
                fleet.on_truth(vid, tr, now)
        if self._alive is not None:
            while (s := self._alive.try_recv()) is not None:
                try:
                    role, pid = keys.parse_alive(s.key_expr, self.arena)
                except ValueError:
                    continue
                tag = f"{role}/{pid}"
                present = s.kind != zenoh.SampleKind.DELETE
                if present:
                    self.alive.add(tag)
                else:
                    self.alive.discard(tag)
                if role == "vehicle":  # a vehicle's token gone: it is lost (state.py), not frozen
                    fleet.on_alive(pid, present, now)
        wall = time.time()
        while (s := self._fault.try_recv()) is not None:
            ev = self.receiver.accept(s.key_expr, s.payload.to_bytes(), wall, self._vehicle_alive)
            if ev is None:
                fleet.rejected += 1
                continue
            self.table.apply(ev)
            fleet.log.add_event(ev)
        before = dict(self.table.faults)
        if self.table.expire():
            for fid, f in before.items():
                if fid not in self.table.faults:
                    fleet.log.add(
                        st.LogEntry(
                            t=time.time(),
                            source=f.source,
                            action="expire",
                            kind=f.kind,
                            target=f.target,
                            detail=f"id={fid}",
                            key=f"expire:{fid}",
                        )
                    )
        self.samples += n
        return n

    def _loop(self) -> None:
        period = 1.0 / self.rate
        next_t = time.monotonic()
        last_trail = last_panel = -math.inf
        last_phases: tuple = ()
        win_t, win_n = time.monotonic(), 0
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                while True:
                    try:
                        fn = self._actions.get_nowait()
                    except queue.Empty:
                        break
                    fn()
                self.drain(t0)
                # no browser on the page: nothing to draw for (a client that connects gets the
                # scene as last pushed, brought up to date by the next frame)
                watched = bool(self.server.get_clients())
                if watched:
                    trails = t0 - last_trail >= 1.0 / self.trail_rate
                    with self.server.atomic():
                        self.scene.update(self.fleet, t0, trails=trails)
                    if trails:
                        last_trail = t0
                    # panels at panel_rate, and at once when any vehicle changes phase (an
                    # emergency must not wait for the next tick)
                    phases = self.fleet.phases()
                    if phases != last_phases or t0 - last_panel >= 1.0 / self.panel_rate:
                        last_panel, last_phases = t0, phases
                        self.panels.update(t0)
                    self.server.flush()
            except Exception as exc:  # a bad frame must not kill the dashboard
                watched = False
                if not self._stop.is_set():
                    self._error(f"render loop: {type(exc).__name__}: {exc}")
                    import traceback

                    traceback.print_exc()
            self.passes += 1
            self.frames += watched
            win_n += watched
            t1 = time.monotonic()
            self.work_ms = 0.9 * self.work_ms + 0.1 * (t1 - t0) * 1e3
            if t1 - win_t >= 1.0:
                self.fps = win_n / (t1 - win_t)
                win_t, win_n = t1, 0
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell behind: don't try to catch up with a burst
                next_t = time.monotonic()
                delay = 0.0
            if delay > 0:
                self._stop.wait(delay)


def open_dashboard_session(
    connect: str | None, credential=None, timeout: float = 30.0
) -> zenoh.Session:
    """A client session to the arena's router at ``connect`` (as ``credential``, an operator's);
    waits for a router to appear."""

    endpoint = connect or zs.LOOPBACK_ROUTER
    deadline = time.monotonic() + timeout
    warned = False
    while True:
        try:
            return zs.open_session(
                "client", connect=[endpoint], timeout_ms=1000, credential=credential
            )
        except zenoh.ZError as exc:
            if time.monotonic() > deadline:
                raise RuntimeError(f"no Zenoh router answers on {endpoint}: {exc}") from None
            if not warned:
                print(f"arena dashboard: waiting for a router on {endpoint} ...", file=sys.stderr)
                warned = True
            time.sleep(0.5)
