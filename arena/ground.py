"""The live ground station (`arena offboard`): arena.offboard for every vehicle, over Zenoh.

For each vehicle discovered through its liveliness token (or its telemetry) it keeps one row of
OFFBOARD_STATE / OFFBOARD_PARAMS / MISSION and runs the same compiled functions as the lockstep
simulator: :func:`arena.offboard.frame_received` on every mocap frame (a state update is due at
10 Hz) and :func:`arena.offboard.command_due` at 60 Hz (a command with the mocap-ok flag). Commands
go out express at real-time priority and are dropped rather than queued under congestion; state
updates are reliable.

A small stage machine per vehicle sits on top (Python, ~60 Hz): wait for the power-on calibration,
take off along a vertical ramp, fly the mission (a hover grid by default, or circles / shuttle
lines at a set speed), re-take-off after an emergency landing once mocap is back, and — Section III
— land with the regular controller when the vehicle's telemetry stops (data-channel failure), until
the data channel is restored.

A vehicle whose liveliness token goes (a ``kill`` fault cuts its power, its process stopped) is no
longer commanded. When its token comes back (the kill cleared: it powers on resting on the floor
where it fell) it starts from scratch, as a new vehicle: wait for its power-on calibration, take off
vertically from where it lies, then fly the mission about its home pad: the reference steps from
the fall point to the mission's start at flight height, a move no longer than its own mission's
extent plus the drift of the fall (about 0.45 s from 1 m, at the speed it had).

``MissionSpec.feedforward`` is the drag the controller feeds forward for every vehicle (`arena
offboard --model`: Vehicle.feedforward() of the model the fleet flies), as the simulator does.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from arena import missions
from arena import offboard as ob
from arena.pads import spawn_position
from channels import fault_board, keys
from channels import messages as msg
from channels import session as zs
from channels.link import LinkedPublisher, reset_link, set_link
from channels.link import warm_up as warm_up_link
from channels.runtime import Pacer, SignalStop, freeze_gc, realtime, rt_priority, undeclare_quietly
from vehicle.jit import jit

WAIT, TAKEOFF, MISSION, LANDING, LANDED, GROUNDED = range(6)
STAGES = ("wait", "takeoff", "mission", "landing", "landed", "grounded")


@jit
def ingest(os, op, frames, n, t_now, upd, due) -> None:
    """frames rows (index, t_capture, x, y, z, qw, qx, qy, qz): frame_received for each."""
    for j in range(n):
        i = int(frames[j, 0])
        due[j] = ob.frame_received(os[i], op[i], frames[j, 2:9], frames[j, 1], t_now, upd[j])


@jit
def commands(os, op, mission, active, t, cmd, due) -> None:
    """command_due for every active vehicle (60 Hz each)."""
    for i in range(os.shape[0]):
        due[i] = False
        if active[i]:
            due[i] = ob.command_due(os[i], op[i], mission[i], t, cmd[i])


@dataclass
class MissionSpec:
    kind: str = "hover"  # hover | circle | line
    height: float = 1.0
    speed: float = 1.0  # m/s along circles / lines
    radius: float = 0.6  # circle radius, m
    length: float = 1.0  # line length, m (2 m pad pitch: room for the turn-around overshoot)
    takeoff_speed: float = 0.6  # m/s
    land_speed: float = 0.5  # m/s
    telemetry_timeout: float = 0.5  # s of silence: data channel lost, land (Sec. III)
    retakeoff: bool = True  # take off again once an emergency-landed vehicle sees mocap
    # no frame for this long: mocap lost. The simulator's 20 ms (OFFBOARD_PARAMS) is 4 frames;
    # live, one descheduled Python process on a shared host can stall that long, so 50 ms here
    mocap_timeout: float = 0.05
    # (drag_lin 1/s, drag_quad 1/m) fed forward by the controller: the fleet's identified drag,
    # arena.campaign.spec.Vehicle.feedforward() of the model the vehicles fly (`--model`)
    feedforward: tuple[float, float] = (0.0, 0.0)


@dataclass
class Track:
    vid: str
    index: int
    stage: int = WAIT
    t_stage: float = 0.0
    home: tuple = (0.0, 0.0)
    t_telemetry: float = -math.inf
    phase: str = ""
    reason: str = ""
    present: bool = True
    cmd_pub: object = None
    upd_pub: object = None
    t_idle: float = math.nan
    landings: int = 0
    has_home: bool = False


class Ground:
    """Records and stage machine of the ground station; transport-free (unit-testable)."""

    def __init__(self, spec: MissionSpec, capacity: int = 16):
        self.spec = spec
        self.tracks: dict[str, Track] = {}
        self.by_index: list[Track] = []
        self._alloc(capacity)

    def _alloc(self, cap: int) -> None:
        os, op, mi = ob.new(cap)
        old = getattr(self, "os", None)
        if old is not None:
            n = len(old)
            os[:n], op[:n], mi[:n] = self.os, self.op, self.mission
        op["mocap_timeout"] = self.spec.mocap_timeout
        op["drag_lin"], op["drag_quad"] = self.spec.feedforward
        self.os, self.op, self.mission = os, op, mi
        self.active = np.zeros(cap, dtype=np.bool_)
        if old is not None:
            self.active[: len(self.by_index)] = [tr.stage in _COMMANDING for tr in self.by_index]
        self.cmd = np.zeros((cap, 5))
        self.due = np.zeros(cap, dtype=np.bool_)

    def add(self, vid: str, t: float) -> Track:
        tr = self.tracks.get(vid)
        if tr is not None:
            if not tr.present:
                # came back (its power back on after a kill, its process restarted, the router
                # back): start from scratch, and forget what its old telemetry said, so that only
                # fresh telemetry (idle after the power-on calibration) can take it off again
                self._reset(tr, t)
                tr.present = True
                tr.phase = tr.reason = ""
                tr.t_telemetry = -math.inf
            return tr
        i = len(self.by_index)
        if i >= len(self.os):
            self._alloc(2 * len(self.os))
        tr = Track(vid, i, t_stage=t)
        # its pad (where the vehicle process powered it on): the hover point even when we meet
        # it already flying (a restarted ground station), so it can be taken over in the air
        tr.home = spawn_position(vid)
        tr.has_home = True
        self.tracks[vid] = tr
        self.by_index.append(tr)
        self._reset(tr, t)
        return tr

    def _reset(self, tr: Track, t: float) -> None:
        i = tr.index
        self.os[i] = ob.OFFBOARD_STATE.new(1)[0]
        # sequence numbers start from the wall clock in ms (> 60 per s of any earlier run), so a
        # restarted ground station is not taken for a replay of stale commands
        seq0 = int(time.time() * 1000.0)
        self.os["cmd_seq"][i] = seq0
        self.os["upd_seq"][i] = seq0
        self.mission[i] = ob.MISSION.new(1)[0]
        self.set_stage(tr, WAIT, t)

    def remove(self, vid: str, t: float) -> None:
        tr = self.tracks.get(vid)
        if tr is not None:
            tr.present = False
            self.set_stage(tr, WAIT, t)

    def set_stage(self, tr: Track, stage: int, t: float) -> None:
        tr.stage = stage
        tr.t_stage = t
        self.active[tr.index] = tr.present and stage in _COMMANDING

    def mocap_ok(self, i: int, t: float) -> bool:
        o = self.os[i]
        return bool(
            o["n_frames"] > self.op["recovery_frames"][i]
            and t - o["t_frame_rx"] <= self.op["mocap_timeout"][i]
        )

    def telemetry(self, tel: msg.Telemetry, t: float) -> None:
        tr = self.tracks.get(tel.id) or self.add(tel.id, t)
        tr.t_telemetry = t
        tr.phase = tel.phase
        tr.reason = tel.reason

    # -------------------------------------------------------------------- the stage machine
    def _takeoff(self, tr: Track, t: float) -> None:
        i, sp = tr.index, self.spec
        p = self.os["pos"][i]
        if tr.stage == WAIT and not tr.has_home:
            tr.home = (float(p[0]), float(p[1]))
            tr.has_home = True
        m = self.mission[i]
        m["kind"] = missions.LINE
        m["p0"] = (p[0], p[1], max(0.0, p[2]))
        m["v"] = (0.0, 0.0, sp.takeoff_speed)
        m["t_start"] = t
        m["yaw"] = 0.0
        self.os["integral"][i] = 0.0
        self.stagger(tr, t)
        self.set_stage(tr, TAKEOFF, t)

    def stagger(self, tr: Track, t: float) -> None:
        """Start tr's commands on its own slot of the 60 Hz period: due at k * period + its phase
        on the offboard clock, phase = frac(index * 0.618...) * period (golden-ratio spacing, even
        for any number of vehicles). Without it a vehicle's phase is the stage-machine tick of its
        take-off, which the vehicles of one process (calibrated together) share: their commands
        then leave in one 2 ms pacer tick for good, and the last of such a burst waits behind the
        others on the way (bench/cmd_latency_breakdown.py: 12 vehicles in one process, bursts of
        up to 6, p99 publish -> accepted 1.7-2.1 ms; spread out, 1-2 per tick, 0.6-0.9 ms)."""
        i = tr.index
        period = float(self.op["period"][i])
        phase = ((i * _GOLDEN) % 1.0) * period
        self.os["t_next_ctrl"][i] = t + (phase - t) % period

    def _mission(self, tr: Track, t: float) -> None:
        i, sp = tr.index, self.spec
        hx, hy = tr.home
        m = self.mission[i]
        m["t_start"] = t
        m["v"] = 0.0
        if sp.kind == "circle":
            m["kind"] = missions.CIRCLE
            m["p0"] = (hx - sp.radius, hy, sp.height)  # the circle passes through home
            m["a"] = (sp.radius, sp.speed)
        elif sp.kind == "line":
            m["kind"] = missions.WAYPOINTS
            m["wp"] = 0.0
            m["wp"][0] = (hx - 0.5 * sp.length, hy, sp.height)  # centred on home, along x
            m["wp"][1] = (hx + 0.5 * sp.length, hy, sp.height)
            m["n_wp"] = 2
            m["a"] = (0.0, sp.speed)
        else:
            m["kind"] = missions.HOVER
            m["p0"] = (hx, hy, sp.height)
        self.set_stage(tr, MISSION, t)

    def _land(self, tr: Track, t: float) -> None:
        i, sp = tr.index, self.spec
        p = self.os["pos"][i]
        m = self.mission[i]
        m["kind"] = missions.LINE
        m["p0"] = (p[0], p[1], p[2])
        m["v"] = (0.0, 0.0, -sp.land_speed)
        m["t_start"] = t
        tr.landings += 1
        self.set_stage(tr, LANDING, t)

    def update_stages(self, t: float) -> None:
        sp = self.spec
        for tr in self.by_index:
            if not tr.present:
                continue
            i = tr.index
            tel_fresh = t - tr.t_telemetry <= sp.telemetry_timeout
            seen = self.mocap_ok(i, t)
            z = float(self.os["pos"][i][2])
            st = tr.stage
            if st == WAIT:
                if tel_fresh and seen and tr.phase == "idle" and tr.reason != "calibrating":
                    self._takeoff(tr, t)
                elif (
                    tel_fresh
                    and seen
                    and tr.has_home
                    and z > 0.3
                    and tr.phase in ("offboard", "emergency_hover", "crash_landing")
                ):
                    # we lost track of it (our restart, a router restart) while it flies:
                    # resume the mission where it is, the estimator has re-converged
                    self.os["integral"][i] = 0.0
                    self.stagger(tr, t)
                    self._mission(tr, t)
            elif st in (TAKEOFF, MISSION):
                if not tel_fresh and t - tr.t_stage > 1.0:
                    self._land(tr, t)  # Sec. III: data channel lost -> land normally
                elif (
                    st == TAKEOFF
                    and t - self.mission["t_start"][i]
                    >= (sp.height - self.mission["p0"][i][2]) / sp.takeoff_speed
                ):
                    self._mission(tr, t)
                elif (
                    sp.retakeoff
                    and seen
                    and tel_fresh
                    and tr.phase in ("idle", "motors_off")
                    and z < 0.15
                    and t - tr.t_stage > 1.0
                ):
                    # an emergency landing ended on the floor and mocap is back: fly again
                    self._takeoff(tr, t)
            elif st == LANDING:
                if z < 0.02 or t - tr.t_stage > (z + 1.0) / sp.land_speed + 5.0:
                    self.set_stage(tr, LANDED, t)
            elif st == LANDED:
                if t - tr.t_stage > 0.5:
                    self.set_stage(tr, GROUNDED, t)  # stop commanding: the vehicle idles
            elif st == GROUNDED:
                if tel_fresh and seen and tr.phase == "idle" and t - tr.t_stage > 1.0:
                    self._takeoff(tr, t)

    def step_commands(self, t: float) -> list[tuple[Track, np.ndarray]]:
        """Commands due now: (track, (c, p, q, r, mocap_ok))."""
        commands(self.os, self.op, self.mission, self.active, t, self.cmd, self.due)
        out = []
        for i in np.flatnonzero(self.due[: len(self.by_index)]):
            tr = self.by_index[i]
            c = self.cmd[i]
            if tr.stage == LANDED:
                c[:4] = 0.0  # on the floor: motors to idle, still under offboard control
            out.append((tr, c))
        return out


_COMMANDING = frozenset({TAKEOFF, MISSION, LANDING, LANDED})
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def warm_up(g: Ground | None = None, frames=None, upd=None, due=None) -> None:
    """Compile (or load) every kernel the loop calls, before the first vehicle depends on it."""
    g = g or Ground(MissionSpec())
    frames = np.zeros((1, 9)) if frames is None else frames
    upd = np.zeros((1, 10)) if upd is None else upd
    due = np.zeros(1, dtype=np.bool_) if due is None else due
    ingest(g.os, g.op, frames, 0, 0.0, upd, due)
    g.step_commands(0.0)
    warm_up_link()


def vehicle_of(key: str, marker: str) -> str:
    parts = key.split("/")
    try:
        return parts[parts.index(marker) + 1]
    except (ValueError, IndexError):
        return ""


def run(
    connect,
    arena: str = "fma",
    spec: MissionSpec | None = None,
    duration: float = 0.0,
    listen=None,
    log=sys.stderr,
) -> int:
    spec = spec or MissionSpec()
    g = Ground(spec)
    frames = np.zeros((4096, 9))
    upd = np.zeros((4096, 10))
    due = np.zeros(4096, dtype=np.bool_)
    warm_up(g, frames, upd, due)

    priority = rt_priority()
    realtime(priority // 2)  # Zenoh's threads inherit it: commands leave without queueing
    session = zs.open_session(connect=connect, listen=listen)
    # the mocap service's batches (one per frame, every visible vehicle), not the per-vehicle keys:
    # one decode per frame instead of one per vehicle, and no subscriber on the per-vehicle keys,
    # so the mocap service does not publish them for us
    poses = zs.queue_subscriber(session, keys.batch(arena, keys.MOCAP_SOURCE, "mocap"), 4096)
    tels = zs.queue_subscriber(session, keys.telemetry(arena, "*"), 16384)
    alive = zs.liveliness_subscriber(session, keys.alive(arena, "vehicle", "*"))
    faults = fault_board.FaultBoard(session, arena, serve=True)
    token = zs.declare_alive(session, keys.alive(arena, "offboard", "offboard"))

    def attach(tr: Track) -> None:
        if tr.cmd_pub is None:
            tr.cmd_pub = LinkedPublisher(zs.command_publisher(session, keys.cmd(arena, tr.vid)))
            tr.upd_pub = LinkedPublisher(zs.data_publisher(session, keys.update(arena, tr.vid)))
            apply_faults(tr)

    def apply_faults(tr: Track) -> None:
        for ch, pub in (("cmd", tr.cmd_pub), ("data", tr.upd_pub)):
            if pub is not None:
                reset_link(pub.link)
                set_link(pub.link, **faults.table.link_state(tr.vid, ch))

    stop = SignalStop()
    freeze_gc()
    realtime(priority // 2)  # below the vehicles' 800 Hz loops
    pacer = Pacer(0.002)
    n_cmd = n_upd = rejected = 0
    print(
        f"arena offboard: mission {spec.kind} on {connect or listen} (arena {arena}, drag "
        f"feed-forward {spec.feedforward[0]:g} /s, {spec.feedforward[1]:g} /m)",
        file=log,
        flush=True,
    )
    try:
        while not stop.flag:
            now = pacer.tick()
            k = pacer.k
            t = now - pacer.t0 + 1.0  # offboard clock (> 0 so t_next_* start due)
            if k % 10 == 1:
                while (s := alive.try_recv()) is not None:
                    vid = vehicle_of(str(s.key_expr), "vehicle")
                    if not vid:
                        continue
                    if zs.is_put(s):
                        attach(g.add(vid, t))
                    else:
                        g.remove(vid, t)
                if faults.poll():
                    for tr in g.by_index:
                        apply_faults(tr)
            while (s := tels.try_recv()) is not None:
                try:
                    tel = msg.decode(s.payload.to_bytes(), msg.Telemetry)
                except msg.RejectedMessage:
                    rejected += 1
                    continue
                known = g.tracks.get(tel.id)
                if known is None:
                    attach(g.add(tel.id, t))  # discovered by its telemetry (no token seen yet)
                    g.telemetry(tel, t)
                elif known.present:
                    g.telemetry(tel, t)
            # frames in -> state updates out (10 Hz each)
            n = 0
            tracks = g.tracks
            while n < len(frames) - 256 and (s := poses.try_recv()) is not None:
                try:
                    pb = msg.decode(s.payload.to_bytes(), msg.MocapBatch)
                except msg.RejectedMessage:
                    rejected += 1
                    continue
                t_caps = msg.capture_times(pb)  # when each row's truth was valid
                rows = pb.rows
                for j, vid in enumerate(pb.ids):
                    tr = tracks.get(vid)
                    if tr is None or not tr.present:
                        continue
                    f = frames[n]
                    f[0] = tr.index
                    f[1] = t_caps[j]
                    f[2:9] = rows[j]
                    n += 1
                    if n >= len(frames):
                        break
            if n:
                ingest(g.os, g.op, frames, n, t, upd, due)
                for j in np.flatnonzero(due[:n]):
                    tr = g.by_index[int(frames[j, 0])]
                    if tr.upd_pub is None:
                        continue
                    u = upd[j].tolist()
                    tr.upd_pub.put(
                        msg.encode(
                            msg.StateUpdate(
                                seq=int(g.os["upd_seq"][tr.index]),
                                x=u[0],
                                y=u[1],
                                z=u[2],
                                vx=u[3],
                                vy=u[4],
                                vz=u[5],
                                phi=u[6],
                                theta=u[7],
                                psi=u[8],
                                stationary=bool(u[9] > 0.5),
                            )
                        ),
                        now,
                    )
                    n_upd += 1
            if k % 4 == 1:  # the stage machine: 125 Hz is plenty (its timeouts are >= 0.5 s)
                g.update_stages(t)
            for tr, c in g.step_commands(t):
                if tr.cmd_pub is None:
                    continue
                tr.cmd_pub.put(
                    msg.encode(
                        msg.Command(
                            seq=int(g.os["cmd_seq"][tr.index]),
                            c=float(min(max(c[0], 0.0), 100.0)),
                            p=float(c[1]),
                            q=float(c[2]),
                            r=float(c[3]),
                            mocap_ok=bool(c[4] > 0.5),
                            sent_ns=time.time_ns(),
                        )
                    ),
                    now,
                )
                n_cmd += 1
            for tr in g.by_index:  # delayed (degraded-link) messages that are due
                if tr.cmd_pub is not None and (tr.cmd_pub._heap or tr.upd_pub._heap):
                    tr.cmd_pub.pump(now)
                    tr.upd_pub.pump(now)
            if duration and t - 1.0 >= duration:
                break
    finally:
        stop.restore()
        undeclare_quietly(token)
        faults.close()
        session.close()
        print(
            f"arena offboard: stopped, {n_cmd} commands, {n_upd} updates, {rejected} rejected",
            file=log,
            flush=True,
        )
    return 0
