"""The dashboard's pure state: what the scene and panels show, with no viser and no Zenoh.

Everything here takes time as an argument (docs/architecture.md, principle 3), so it is
unit-tested with synthetic time (tests/test_dashboard_state.py). The viser shell
(dashboard/app.py, scene.py, panels.py) only reads it.

- :data:`PHASE_COLORS`: the supervisor phase (Fig. 4) -> RGB as in the paper's Fig. 5 (blue
  offboard, red emergency hover, green crash landing, grey idle, black motors off).
- :class:`Trail`: a ring buffer of the last few seconds of true positions with the phase at each
  sample, turned into phase-colored line segments (the style of the paper's Fig. 5).
- :class:`PlotBuffer`: per-vehicle time series of speed, roll and pitch, truth vs onboard estimate.
- :class:`EventLog`: every fault injection / clear / expiry with time and source, deduplicated (our
  own injections are logged when sent and arrive again on the fault keys).
- :class:`FleetState`: one :class:`VehicleState` per vehicle, the fleet-panel rows, and the
  emergency-banner condition.

A vehicle whose liveliness token goes away (its process was killed, or the ``kill`` fault powered it
off) is *lost*: it cannot be flying under anyone's control, so its last telemetry must not go on
being shown as if it were. Its phase reads ``lost`` (violet, :data:`LOST_COLOR`), it keeps its row
and a translucent marker at its last known position (where an operator would go and look for it),
its trail is dropped, and the banner names it for as long as it is gone. The token is the
authority: stale telemetry still in flight does not revive a lost vehicle, and a vehicle whose
telemetry merely stops (a data-link cut) is *stale*, not lost. When its token comes back (a
restarted process, a cleared ``kill`` fault) it starts afresh: the previous life's telemetry and
truth are dropped, so a restarted clock or sequence number is taken as it comes.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from vehicle import rotation
from vehicle.phases import PHASES

PHASE_COLORS: dict[str, tuple[int, int, int]] = {
    "offboard": (30, 100, 230),  # blue
    "emergency_hover": (230, 30, 30),  # red
    "crash_landing": (20, 170, 60),  # green
    "idle": (140, 140, 140),  # grey
    "motors_off": (10, 10, 10),  # black
    "soft_landing": (0, 160, 160),  # teal
}
PHASE_COLOR_NAMES = {
    "offboard": "blue",
    "emergency_hover": "red",
    "crash_landing": "green",
    "idle": "grey",
    "motors_off": "black",
    "soft_landing": "teal",
}
UNKNOWN_COLOR = (200, 0, 200)  # magenta: a phase this dashboard does not know
STALE_COLOR = (255, 170, 0)  # orange: used in the panel for a vehicle whose telemetry has stopped
LOST = "lost"  # the phase shown for a vehicle whose liveliness token is gone
LOST_COLOR = (90, 20, 140)  # violet: lost (no phase colour, the orange of stale, or the magenta)

# phases that raise the banner: the vehicle is no longer under offboard control and is in the air
# or falling. "idle" (landed, motors off) is shown grey but is not an emergency in progress.
EMERGENCY_PHASES = frozenset({"emergency_hover", "crash_landing", "soft_landing", "motors_off"})

STALE_AFTER = 1.0  # s without telemetry before a vehicle is flagged stale


def phase_color(phase: str) -> tuple[int, int, int]:
    if phase == LOST:
        return LOST_COLOR
    return PHASE_COLORS.get(phase, UNKNOWN_COLOR)


def phase_color_name(phase: str) -> str:
    if phase == LOST:
        return LOST
    return PHASE_COLOR_NAMES.get(phase, "magenta")


def phase_index(phase: str) -> int:
    try:
        return PHASES.index(phase)
    except ValueError:
        return len(PHASES)


_COLOR_TABLE = np.array([*PHASE_COLORS.values(), UNKNOWN_COLOR], dtype=np.uint8)


def quat_to_roll_pitch_yaw(
    qw: float, qx: float, qy: float, qz: float
) -> tuple[float, float, float]:
    """(phi, theta, psi) of R = R3(psi) R2(theta) R1(phi), eqs (8)-(10), via vehicle.rotation."""
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) or 1.0
    psi, theta, phi = rotation.quat_to_euler(qw / n, qx / n, qy / n, qz / n)
    return phi, theta, psi


def roll_pitch_yaw_to_quat(
    phi: float, theta: float, psi: float
) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of R3(psi) R2(theta) R1(phi), via vehicle.rotation."""
    return rotation.euler_to_quat(psi, theta, phi)


class Trail:
    """The last ``horizon`` seconds of positions, each tagged with the phase it was flown in.

    Samples closer than ``min_dt`` to the previous one are dropped, so the buffer size (and the
    segment message sent to the browser) stays bounded whatever the truth rate.
    """

    def __init__(self, horizon: float = 4.0, min_dt: float = 0.05, capacity: int | None = None):
        self.horizon = float(horizon)
        self.min_dt = float(min_dt)
        self.capacity = capacity or int(math.ceil(horizon / max(min_dt, 1e-3))) + 2
        self._t = np.full(self.capacity, -np.inf)
        self._p = np.zeros((self.capacity, 3))
        self._ph = np.zeros(self.capacity, dtype=np.int16)
        self._head = 0  # next slot to write
        self._n = 0
        self.version = 0  # bumped on every accepted sample (the scene re-sends only on change)

    def __len__(self) -> int:
        return self._n

    def push(self, t: float, pos, phase: str) -> bool:
        """Add a sample; False if it was too close in time to the previous one (and dropped)."""
        if self._n:
            last = (self._head - 1) % self.capacity
            if t - self._t[last] < 0.999 * self.min_dt and phase_index(phase) == self._ph[last]:
                return False
            if t < self._t[last]:  # time went backwards (a restarted source): start afresh
                self.clear()
        self._t[self._head] = t
        self._p[self._head] = pos
        self._ph[self._head] = phase_index(phase)
        self._head = (self._head + 1) % self.capacity
        self._n = min(self._n + 1, self.capacity)
        self.version += 1
        return True

    def clear(self) -> None:
        self._n = 0
        self._head = 0
        self._t[:] = -np.inf
        self.version += 1

    def samples(self, now: float | None = None):
        """(t, positions, phase indices) in time order, only those within the horizon of ``now``
        (default: the newest sample)."""
        if not self._n:
            return np.empty(0), np.empty((0, 3)), np.empty(0, dtype=np.int16)
        idx = (self._head - self._n + np.arange(self._n)) % self.capacity
        t = self._t[idx]
        ref = t[-1] if now is None else now
        keep = t >= ref - self.horizon
        idx = idx[keep]
        return self._t[idx], self._p[idx], self._ph[idx]

    def segments(self, now: float | None = None):
        """(points (K, 2, 3), colors (K, 2, 3) uint8): one segment per consecutive sample pair,
        colored by the phase at the segment's end (where the vehicle was when it got there)."""
        _, p, ph = self.samples(now)
        if len(p) < 2:
            return np.zeros((0, 2, 3), dtype=np.float32), np.zeros((0, 2, 3), dtype=np.uint8)
        pts = np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)
        col = _COLOR_TABLE[np.minimum(ph[1:], len(_COLOR_TABLE) - 1)]
        colors = np.repeat(col[:, None, :], 2, axis=1)
        return pts, colors


PLOT_SERIES = (
    "speed_truth",
    "speed_est",
    "roll_truth",
    "roll_est",
    "pitch_truth",
    "pitch_est",
)


class PlotBuffer:
    """Fixed-capacity time series for the vehicle panel's plots (degrees for angles, m/s speed).

    Truth and estimate arrive on different messages at different rates; each sample row holds the
    latest of both at the time of the row (a row is added per accepted truth or telemetry sample,
    at most one per ``min_dt``).
    """

    def __init__(self, horizon: float = 10.0, min_dt: float = 0.05):
        self.horizon = float(horizon)
        self.min_dt = float(min_dt)
        self.capacity = int(math.ceil(horizon / min_dt)) + 2
        self._rows: deque[tuple[float, ...]] = deque(maxlen=self.capacity)
        self.latest = dict.fromkeys(PLOT_SERIES, math.nan)
        self._last_t = -math.inf
        self.version = 0

    def update(self, t: float, **values: float) -> bool:
        for k, v in values.items():
            if k not in self.latest:
                raise KeyError(k)
            self.latest[k] = float(v)
        if t - self._last_t < 0.999 * self.min_dt and t >= self._last_t:
            return False
        if t < self._last_t:
            self._rows.clear()
        self._last_t = t
        self._rows.append((t, *(self.latest[k] for k in PLOT_SERIES)))
        self.version += 1
        return True

    def __len__(self) -> int:
        return len(self._rows)

    def arrays(self, now: float | None = None, relative: bool = True) -> tuple[np.ndarray, ...]:
        """(t, speed_truth, speed_est, roll_truth, roll_est, pitch_truth, pitch_est), the last
        ``horizon`` seconds; t relative to ``now`` (<= 0) when ``relative``."""
        if not self._rows:
            return tuple(np.zeros(0) for _ in range(1 + len(PLOT_SERIES)))
        a = np.array(self._rows, dtype=np.float64)
        ref = a[-1, 0] if now is None else now
        a = a[a[:, 0] >= ref - self.horizon]
        t = a[:, 0] - ref if relative else a[:, 0]
        return (t, *(a[:, i + 1] for i in range(len(PLOT_SERIES))))


@dataclass
class LogEntry:
    t: float  # wall-clock time (time.time()) of the event
    source: str  # cli | dashboard | campaign | test | (expiry)
    action: str  # inject | clear | expire | active
    kind: str
    target: str
    detail: str = ""
    key: str = ""

    def line(self) -> str:
        tm = time.strftime("%H:%M:%S", time.localtime(self.t)) + f".{int(self.t * 1000) % 1000:03d}"
        tgt = self.target or "all"
        if self.action == "clear":  # "clear all", "clear v01", "clear occlude v01"
            what = " ".join(x for x in (self.kind, tgt if self.kind or self.target else "all") if x)
        else:
            what = f"{self.kind} {tgt}"
        s = f"{tm} [{self.source}] {self.action} {what}"
        return f"{s} {self.detail}".rstrip()


class EventLog:
    """The fault event log: injections and clears from every source, newest last."""

    def __init__(self, maxlen: int = 500):
        self.entries: deque[LogEntry] = deque(maxlen=maxlen)
        self._seen: deque[str] = deque(maxlen=4 * maxlen)
        self._seen_set: set[str] = set()
        self.version = 0

    def _mark(self, key: str) -> bool:
        if key in self._seen_set:
            return False
        if len(self._seen) == self._seen.maxlen:
            self._seen_set.discard(self._seen[0])
        self._seen.append(key)
        self._seen_set.add(key)
        return True

    def add(self, entry: LogEntry) -> bool:
        """Append unless an entry with the same key was already logged; True if appended."""
        if entry.key and not self._mark(entry.key):
            return False
        self.entries.append(entry)
        self.version += 1
        return True

    def add_event(self, ev, action: str | None = None) -> bool:
        """Log a channels fault event (arena.faults.Fault or Clear), by duck typing."""
        if hasattr(ev, "duration"):  # a Fault
            dur = "" if math.isinf(ev.duration) else f"for {ev.duration:g} s"
            extra = []
            if ev.kind == "latency":
                extra.append(f"{ev.delay * 1e3:g} ms +{ev.jitter * 1e3:g} ms ({ev.link})")
            if ev.kind == "loss":
                extra.append(f"p={ev.loss:g} ({ev.link})")
            detail = " ".join([dur, *extra]).strip()
            act = action or "inject"
            key = f"{act}:{ev.id}"
        else:  # a Clear
            detail = f"id={ev.id}" if ev.id else ""
            act = action or "clear"
            key = f"{act}:{ev.id}:{ev.kind}:{ev.target}:{ev.source}:{ev.t!r}"
        return self.add(
            LogEntry(
                t=ev.t or time.time(),
                source=getattr(ev, "source", "?"),
                action=act,
                kind=ev.kind,
                target=ev.target,
                detail=detail,
                key=key,
            )
        )

    def lines(self, n: int = 20) -> list[str]:
        """The newest ``n`` entries, newest first."""
        return [e.line() for e in list(self.entries)[-n:][::-1]]


@dataclass
class VehicleState:
    id: str
    telemetry: object | None = None  # channels.messages.Telemetry, last accepted
    truth: object | None = None  # channels.messages.Truth, last accepted
    t_telemetry: float = -math.inf  # local monotonic time of the last telemetry
    t_truth: float = -math.inf
    n_telemetry: int = 0
    n_truth: int = 0
    trail: Trail = field(default_factory=Trail)
    plot: PlotBuffer = field(default_factory=PlotBuffer)
    transitions: list = field(default_factory=list)  # merged Transition log, oldest first
    _trans_keys: set = field(default_factory=set)
    phase_changed_at: float = -math.inf
    last_emergency_at: float = -math.inf  # loop time of the last telemetry in an emergency phase
    token: bool | None = None  # liveliness: True alive, False gone, None not heard of
    lost_at: float = -math.inf  # loop time its token went away
    lives: int = 1  # 1 + how often it came back after being lost

    @property
    def lost(self) -> bool:
        return self.token is False

    @property
    def phase(self) -> str:
        if self.lost:
            return LOST
        return self.telemetry.phase if self.telemetry is not None else "unknown"

    @property
    def last_phase(self) -> str:
        """The phase of its last telemetry, lost or not."""
        return self.telemetry.phase if self.telemetry is not None else "unknown"

    def stale(self, now: float) -> bool:
        return now - self.t_telemetry > STALE_AFTER

    def position(self):
        """(x, y, z) truth if known, else the onboard estimate, else None."""
        if self.truth is not None:
            return (self.truth.x, self.truth.y, self.truth.z)
        if self.telemetry is not None:
            return (self.telemetry.x, self.telemetry.y, self.telemetry.z)
        return None

    def speed_truth(self) -> float:
        tr = self.truth
        return math.nan if tr is None else math.sqrt(tr.vx**2 + tr.vy**2 + tr.vz**2)

    def speed_est(self) -> float:
        # velocity is in the yawed frame (eq 12): its norm is the world-frame speed
        tm = self.telemetry
        return math.nan if tm is None else math.sqrt(tm.vx**2 + tm.vy**2 + tm.vz**2)


class FleetState:
    """Every vehicle the dashboard has heard from; updated by the drain loop, read by the GUI."""

    def __init__(self, trail_horizon: float = 4.0, plot_horizon: float = 10.0):
        self.vehicles: dict[str, VehicleState] = {}
        self.trail_horizon = trail_horizon
        self.plot_horizon = plot_horizon
        self.log = EventLog()
        self.rejected = 0  # payloads that failed to decode or validate
        self.version = 0  # bumped when a vehicle appears, is lost or comes back
        self._tokens: dict[str, bool] = {}  # liveliness of vehicles not heard from otherwise yet

    def vehicle(self, vid: str) -> VehicleState:
        v = self.vehicles.get(vid)
        if v is None:
            v = VehicleState(
                vid,
                trail=Trail(self.trail_horizon),
                plot=PlotBuffer(self.plot_horizon),
                token=self._tokens.pop(vid, None),
            )
            self.vehicles[vid] = v
            self.version += 1
        return v

    def on_alive(self, vid: str, present: bool, now: float) -> VehicleState | None:
        """A vehicle's liveliness token appeared (``present``) or went away.

        Going away makes the vehicle lost (module docstring). Coming back after that is a new
        life: the old telemetry and truth are dropped, so the vehicle shows no phase or pose until
        its new telemetry arrives. A token of a vehicle never heard from is remembered, not shown:
        a row needs telemetry or truth to say anything.
        """
        v = self.vehicles.get(vid)
        if v is None:
            self._tokens[vid] = present
            return None
        if present and v.lost:
            v.telemetry = v.truth = None
            v.t_telemetry = v.t_truth = now  # stale from now on if no telemetry follows
            v.trail.clear()
            v.phase_changed_at = now
            v.lives += 1
            self.version += 1
        elif not present and not v.lost:
            v.lost_at = v.phase_changed_at = now
            v.trail.clear()
            self.version += 1
        v.token = present
        return v

    def ids(self) -> list[str]:
        return sorted(self.vehicles)

    def phases(self) -> tuple:
        """((id, phase), ...) of every vehicle: compared frame to frame to spot a change."""
        return tuple((vid, self.vehicles[vid].phase) for vid in self.ids())

    def on_telemetry(self, tel, now: float) -> VehicleState:
        v = self.vehicle(tel.id)
        old = v.telemetry
        if old is not None and tel.seq < old.seq and old.t - tel.t < 1.0:
            return v  # an out-of-order older sample (not a restart): keep the newer one
        if old is None or old.phase != tel.phase:
            v.phase_changed_at = now
        v.telemetry = tel
        v.t_telemetry = now
        if tel.phase in EMERGENCY_PHASES:
            v.last_emergency_at = now
        v.n_telemetry += 1
        for tr in tel.transitions:
            k = (round(tr.t, 6), tr.src, tr.dst, tr.reason)
            if k not in v._trans_keys:
                v._trans_keys.add(k)
                v.transitions.append(tr)
        if len(v.transitions) > 200:
            del v.transitions[:-200]
        v.plot.update(
            now,
            speed_est=v.speed_est(),
            roll_est=math.degrees(tel.phi),
            pitch_est=math.degrees(tel.theta),
        )
        if not v.lost and (v.truth is None or now - v.t_truth > 0.5):
            v.trail.push(now, (tel.x, tel.y, tel.z), tel.phase)  # no truth: trail the estimate
        return v

    def on_truth(self, vid: str, truth, now: float) -> VehicleState:
        v = self.vehicle(vid)
        v.truth = truth
        v.t_truth = now
        v.n_truth += 1
        phi, theta, _ = quat_to_roll_pitch_yaw(truth.qw, truth.qx, truth.qy, truth.qz)
        v.plot.update(
            now,
            speed_truth=v.speed_truth(),
            roll_truth=math.degrees(phi),
            pitch_truth=math.degrees(theta),
        )
        if not v.lost:
            v.trail.push(now, (truth.x, truth.y, truth.z), v.phase)
        return v

    def row(self, vid: str, now: float) -> dict:
        v = self.vehicles[vid]
        tm = v.telemetry
        pos = v.position()
        sp = v.speed_truth()
        if math.isnan(sp):
            sp = v.speed_est()
        return dict(
            id=vid,
            phase=v.phase,
            color=phase_color_name(v.phase),
            stale=v.stale(now),
            cmd_age=math.nan if tm is None else tm.cmd_age,
            update_age=math.nan if tm is None else tm.update_age,
            mocap_ok=None if tm is None else bool(tm.mocap_ok),
            speed=sp,
            height=math.nan if pos is None else pos[2],
            reason="" if tm is None else tm.reason,
            telemetry_age=now - v.t_telemetry,
            phase_since=v.phase_changed_at,  # the loop's clock (time.monotonic()) at the change
            lost=v.lost,
            lost_for=now - v.lost_at if v.lost else math.nan,
            last_phase=v.last_phase,
        )

    def rows(self, now: float) -> list[dict]:
        return [self.row(vid, now) for vid in self.ids()]

    def lost(self) -> list[str]:
        """IDs of vehicles whose liveliness token is gone."""
        return [vid for vid in self.ids() if self.vehicles[vid].lost]

    def lost_banner(self, now: float) -> str | None:
        """The banner text for lost vehicles (with how long, and what they were doing), or None."""
        lost = self.lost()
        if not lost:
            return None
        parts = []
        for vid in lost:
            v = self.vehicles[vid]
            pos = v.position()
            where = "" if pos is None else f" at {pos[2]:.1f} m"
            parts.append(
                f"{vid} gone {fmt_age(now - v.lost_at)} (last {v.last_phase.replace('_', ' ')}"
                f"{where})"
            )
        return "VEHICLE LOST — " + "; ".join(parts)

    def emergencies(self) -> list[str]:
        """IDs of vehicles whose last known phase is an emergency phase."""
        return [vid for vid in self.ids() if self.vehicles[vid].phase in EMERGENCY_PHASES]

    def recent_emergencies(self, now: float, hold: float = 5.0) -> list[str]:
        """IDs not in an emergency now but in one less than ``hold`` seconds ago."""
        return [
            vid
            for vid in self.ids()
            if self.vehicles[vid].phase not in EMERGENCY_PHASES
            and now - self.vehicles[vid].last_emergency_at < hold
        ]

    def banner(self, now: float | None = None) -> str | None:
        """The banner text when any vehicle is in an emergency phase, else None."""
        em = self.emergencies()
        if not em:
            return None
        parts = []
        for vid in em:
            v = self.vehicles[vid]
            tm = v.telemetry
            parts.append(f"{vid}: {tm.phase.replace('_', ' ')} ({tm.reason})")
        return "EMERGENCY — " + "; ".join(parts)


def fmt_age(x: float) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    if math.isinf(x):
        return "never"
    if x < 1.0:
        return f"{x * 1e3:.0f} ms"
    return f"{x:.1f} s"


def fmt_num(x: float, unit: str = "", digits: int = 2) -> str:
    if x is None or math.isnan(x):
        return "–"
    return f"{x:.{digits}f}{unit}"
