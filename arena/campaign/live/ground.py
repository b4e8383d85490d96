"""The campaign's ground station on the live fleet: arena.ground.Ground flying trials.

The offboard controller runs in the campaign's own process, with the records and the stage
machine of `arena offboard` (arena.stages): each vehicle waits for its power-on calibration,
takes off, flies to the start of its lane's run-up and holds there (task TRIAL); once every
vehicle of the flight has held for ``SETTLE`` s the flight is released and all lines start
together. Each trial's fault starts by the simulator's own trigger (arena.stages.fault_due) and
is injected over Zenoh (channels.fault_board); the trial ends as it does in the simulator, at
rest on the floor ``T_AFTER`` s after its fault, or at the campaign's duration.

Commands and state updates go through link models with the campaign's [link] delay, jitter and
loss (less ``LIVE_LATENCY``, what the real path already costs), and mocap frames are used
``mocap_delay`` after their capture time, so the updates are about as old as the firmware's
N = 21 steps assume. Per vehicle the truth (200 Hz), the telemetry (30 Hz, with the supervisor's
transitions) and the mocap capture times are recorded for the analysis (arena.campaign.live
.analysis).
"""

from __future__ import annotations

import collections
import gc
import math
import time
from collections.abc import Callable

import numpy as np

from arena import ground, stages
from arena.campaign.live.plan import TAKEOFF_SPEED, TRANSIT_SPEED, Flight, Lane, trial_vehicle
from arena.campaign.spec import Campaign
from arena.ground_process import command_message, update_message
from arena.offboard import set_feedforward
from arena.processes import Child, Children
from channels import fault_board, faults, keys
from channels import messages as msg
from channels import session as zs
from channels.fault_board import FaultBoard
from channels.link import LinkedPublisher, reset_link, set_link
from vehicle.phases import PHASES

SETTLE = 1.5  # s of hold at the run-up start before the flight starts
T_AFTER = 1.0  # s of rest after the landing before the run stops (as the simulator)
DATA_SILENCE = 0.5  # s of telemetry silence before the ground lands a vehicle (Sec. III)
LOOP_PERIOD = 0.002  # s, the ground loop
LIVE_LATENCY = 0.002  # s the real path already adds to a command / update (loop + transport)
# s, the ground station's mocap-lost timeout: the simulator's 20 ms (OFFBOARD_PARAMS, 4 frames)
# trips on every scheduling hiccup of a loaded 2-core host, so 50 ms, as `arena offboard`; the
# fail-safe then starts SIM_DETECTION_LAG s later than in the simulator (analysis.agreement)
MOCAP_TIMEOUT = 0.05
SIM_MOCAP_TIMEOUT = 0.02  # arena.offboard OFFBOARD_PARAMS.mocap_timeout, what the simulator uses
SIM_DETECTION_LAG = MOCAP_TIMEOUT - SIM_MOCAP_TIMEOUT
READY_TIMEOUT = 60.0  # s for a flight's vehicles to start, calibrate, take off and line up
LINGER = 0.3  # s after the last run stopped, for the last telemetry
OWNER = "campaign"  # the campaign's ground station, owner of its vehicles (arena.ground)


class LiveError(RuntimeError):
    """The live fleet could not fly the campaign (a process died, a vehicle never lined up)."""


class TrialGround:
    """The campaign's side of the live arena: its session, subscriptions and fault board."""

    def __init__(
        self,
        c: Campaign,
        session,
        arena: str,
        mocap_timeout: float = MOCAP_TIMEOUT,
        stopped: Callable[[], bool] = lambda: False,
    ):
        self.c = c
        self.stopped = stopped  # SIGINT / SIGTERM arrived: the flight ends with KeyboardInterrupt
        self.session = session
        self.arena = arena
        self.mocap_timeout = mocap_timeout
        self.tels = zs.queue_subscriber(session, keys.telemetry(arena, "*"), 100_000)
        self.truths = zs.queue_subscriber(session, keys.truth(arena, "*"), 200_000)
        self.poses = zs.queue_subscriber(session, keys.mocap(arena, "*"), 100_000)
        self.board = FaultBoard(session, arena, serve=False, fetch=False)
        self.token = zs.declare_alive(session, keys.alive(arena, "offboard", OWNER))
        self.max_gap = 0.0  # s, the longest pause of the ground loop (scheduling)

    def close(self) -> None:
        for h in (self.tels, self.truths, self.poses, self.token):
            try:
                h.undeclare()
            except Exception:
                pass
        self.board.close()

    # ----------------------------------------------------------------- links and faults
    def _apply_links(self, lane: Lane) -> None:
        lk = self.c.link
        tab = self.board.table
        for ch, pub in (("cmd", lane.cmd_pub), ("data", lane.upd_pub)):
            st = tab.link_state(lane.vid, ch)
            reset_link(pub.link)
            set_link(
                pub.link,
                delay=max(st["delay"], getattr(lk, f"{ch}_delay") - LIVE_LATENCY, 0.0),
                jitter=max(st["jitter"], getattr(lk, f"{ch}_jitter")),
                loss=max(st["loss"], getattr(lk, f"{ch}_loss")),
                down=st["down"],
            )

    def _inject(self, flight: Flight, lane: Lane, now: float) -> None:
        f = self.c.case[lane.trial.case_index].fault
        if flight.global_outage:
            ev = fault_board.inject(
                self.session, self.arena, "mocap_outage", "", f.duration, source="campaign"
            )
            self.board.table.apply(ev)
            for o in flight.lanes:
                o.t_inject, o.fault_id = now, ev.id
            return
        # a mocap outage of one trial's vehicle is its occlusion: the same for that vehicle
        kind = "occlusion" if f.kind == "mocap_outage" else f.kind
        ev = fault_board.inject(
            self.session, self.arena, kind, lane.vid, f.duration, source="campaign"
        )
        self.board.table.apply(ev)  # our own publishers go down now, not on the echo
        lane.t_inject, lane.fault_id = now, ev.id
        if kind in ("command_loss", "data_loss"):
            self._apply_links(lane)

    def _due(self, lane: Lane, tau: float) -> bool:
        f = lane.fault
        if f["fault_kind"] == 0 or not math.isnan(lane.t_inject) or tau < 0.0:
            return False
        return stages.fault_due(f["trigger"], f["trigger_value"], f["not_before"], tau, lane.last_x)

    # ----------------------------------------------------------------- one flight
    def fly(
        self,
        flight: Flight,
        procs: Children,
        vehicles: Child,
        progress: Callable[[float], None] | None = None,
    ) -> None:
        """Fly one flight to its end. The garbage collector is off meanwhile: a full collection
        over the growing recordings stalls the loop for tens of ms, longer than the vehicles'
        50 ms command timeout (every vehicle then enters a spurious emergency)."""
        was = gc.isenabled()
        gc.disable()
        try:
            self._fly(flight, procs, vehicles, progress)
        finally:
            if was:
                gc.enable()

    def _new_ground(self, flight: Flight) -> ground.Ground:
        c = self.c
        spec = ground.MissionSpec(
            kind="trial",
            height=c.height,
            takeoff_speed=TAKEOFF_SPEED,
            telemetry_timeout=DATA_SILENCE,
            retakeoff=False,
            mocap_timeout=self.mocap_timeout,
        )
        g = ground.Ground(spec, capacity=len(flight.lanes), owner=OWNER)
        g.grounds_alive.add(OWNER)
        for lane in flight.lanes:
            lane.index = g.add(lane.vid, 1.0).index
            gp, op = g.gp[lane.index], g.op[lane.index]
            x, y = lane.run_start
            gp["start"] = (x, y, c.height)
            gp["velocity"] = (lane.trial.initial_speed, 0.0, 0.0)
            gp["transit_speed"] = TRANSIT_SPEED
            gp["t_after"] = T_AFTER
            gp["t_end"] = c.duration
            op["update_period"] = 1.0 / c.link.update_rate_hz
            set_feedforward(op, trial_vehicle(c, lane.trial))  # the drag of its vehicle
            lane.cmd_pub = LinkedPublisher(
                zs.command_publisher(self.session, keys.cmd(self.arena, lane.vid))
            )
            lane.upd_pub = LinkedPublisher(
                zs.data_publisher(self.session, keys.update(self.arena, lane.vid))
            )
            g.tracks[lane.vid].lease_pub = zs.data_publisher(
                self.session, keys.lease(self.arena, lane.vid)
            )
            self._apply_links(lane)
        return g

    def _fly(self, flight: Flight, procs: Children, vehicles: Child, progress) -> None:
        c = self.c
        g = self._new_ground(flight)
        frames = np.zeros((4096, 9))
        upd = np.zeros((4096, 10))
        due = np.zeros(4096, dtype=np.bool_)
        ground.warm_up(g, frames, upd, due)
        by_id = {lane.vid: lane for lane in flight.lanes}
        pending: collections.deque = collections.deque()
        mocap_hold = max(0.0, c.link.mocap_delay - LIVE_LATENCY)
        t_ready_limit = time.monotonic() + READY_TIMEOUT
        t_hold: dict[str, float] = {}
        t_end = math.inf
        base = time.monotonic()
        kstep = 0
        t_prev = base
        while True:
            if self.stopped():
                raise KeyboardInterrupt
            kstep += 1
            deadline = base + kstep * LOOP_PERIOD
            now = time.monotonic()
            if now < deadline:
                time.sleep(deadline - now)
                now = time.monotonic()
            elif now - deadline > 0.25:
                base = now - kstep * LOOP_PERIOD
            tg = now - base + 1.0  # ground clock, as arena.ground_process
            self.max_gap = max(self.max_gap, now - t_prev)
            t_prev = now
            # ------------------------------------------------------------ inputs
            self._telemetry(g, by_id, now, tg)
            self._truth(by_id, now)
            self._poses(by_id, pending, mocap_hold)
            n = 0
            while pending and pending[0][0] <= now and n < len(frames):
                _, i, p = pending.popleft()
                f = frames[n]
                f[0] = i
                f[1] = p.t
                f[2:9] = (p.x, p.y, p.z, p.qw, p.qx, p.qy, p.qz)
                n += 1
            if n:  # frames due -> state updates out (10 Hz each)
                g.ingest(frames, n, tg, upd, due)
                for j in np.flatnonzero(due[:n]):
                    lane = flight.lanes[int(frames[j, 0])]
                    if g.owned[lane.index]:
                        seq = int(g.ob["upd_seq"][lane.index])
                        u = update_message(seq, upd[j].tolist(), g.token)
                        lane.upd_pub.put(msg.encode(u), now)
            if self.board.poll():
                for lane in flight.lanes:
                    self._apply_links(lane)
            if kstep % 10 == 0:
                for tr, lease in g.lease_requests(tg):
                    tr.lease_pub.put(msg.encode(lease))
            # ------------------------------------------------------------ stages
            g.update_stages(tg)
            if math.isnan(flight.T0):
                for lane in flight.lanes:
                    if g.gs["stage"][lane.index] == stages.HOLD:
                        t_hold.setdefault(lane.vid, now)
                if len(t_hold) == len(flight.lanes) and now - max(t_hold.values()) >= SETTLE:
                    self._release(g, flight, now, tg)
                elif now > t_ready_limit:
                    raise LiveError(
                        f"flight {flight.index}: not lined up after {READY_TIMEOUT:g} s: "
                        + ", ".join(
                            f"{lane.vid} ({g.stage(lane.vid)}, phase {lane.phase or '-'})"
                            for lane in flight.lanes
                            if lane.vid not in t_hold
                        )
                        + "\n"
                        + procs.log(vehicles.name)
                    )
            else:
                self._trials(g, flight, now)
            # ------------------------------------------------------------ commands out
            for tr, cm in g.step_commands(tg):
                lane = by_id[tr.vid]
                cm_msg = command_message(int(g.ob["cmd_seq"][tr.index]), cm, g.token)
                lane.cmd_pub.put(msg.encode(cm_msg), now)
            for lane in flight.lanes:
                lane.cmd_pub.pump(now)
                lane.upd_pub.pump(now)
            if kstep % 50 == 0:
                dead = procs.dead()
                if dead:
                    raise LiveError(
                        f"process {dead[0].name} exited during flight {flight.index}\n"
                        + procs.log(dead[0].name)
                    )
                if progress is not None and not math.isnan(flight.T0):
                    progress(min(1.0, max(0.0, (now - flight.T0) / c.duration)))
            if all(g.gs["stage"][lane.index] == stages.DONE for lane in flight.lanes):
                if math.isinf(t_end):
                    t_end = now + LINGER
                elif now >= t_end:
                    break
        for lane in flight.lanes:
            lane.lost = bool(g.gs["losses"][lane.index] > 0)
            for pub in (lane.cmd_pub, lane.upd_pub, g.tracks[lane.vid].lease_pub):
                try:
                    pub.undeclare()
                except Exception:
                    pass
        # clear what is left of this flight's faults, so the next flight starts clean
        for fid in {lane.fault_id for lane in flight.lanes if lane.fault_id}:
            fault_board.clear(self.session, self.arena, fault_id=fid, source="campaign")
            self.board.table.apply(faults.make_clear(fault_id=fid, source="campaign"))

    def _release(self, g: ground.Ground, flight: Flight, now: float, tg: float) -> None:
        """Start every line together: trial time 0 is ``lead`` s from now, each lane's reference
        setting off its own run-up earlier."""
        lead = max(lane.runup for lane in flight.lanes)
        flight.T0 = now + 0.05 + lead
        for lane in flight.lanes:
            i = lane.index
            stages.release(g.gs[i], g.mission[i], tg + 0.05 + lead - lane.runup, tg)
            # the run-up flies on PD + velocity feed-forward: the integral's slow mode (~4 s)
            # would still lag the line at trial time 0; the simulator's trial starts in steady
            # flight with a zero integral
            lane.ki = g.op["ki"][i].copy()
            g.op["ki"][i] = 0.0
            g.ob["integral"][i] = 0.0

    def _trials(self, g: ground.Ground, flight: Flight, now: float) -> None:
        """Each released lane at trial time tau: the full controller from trial time 0, its
        fault when due, its end at rest or at the campaign's duration."""
        tau = now - flight.T0
        for lane in flight.lanes:
            i = lane.index
            if lane.ki is not None and tau >= 0.0:
                g.op["ki"][i] = lane.ki  # trial time 0: the full controller, a zero integral
                g.ob["integral"][i] = 0.0
                lane.ki = None
                lane.late0 = lane.late
            if self._due(lane, tau):
                self._inject(flight, lane, now)
            if g.gs["stage"][i] == stages.DONE:
                continue
            z = lane.truth[-1][4] if lane.truth else math.inf
            phase = PHASES.index(lane.phase) if lane.phase in PHASES else -1
            onset = not math.isnan(lane.t_inject)
            if stages.trial_end(g.gs[i], g.gp[i], stages.at_rest(z <= 0.0, phase), onset, tau, 0.0):
                lane.tau_stop = min(tau, self.c.duration)

    # ----------------------------------------------------------------- recording
    def _telemetry(self, g: ground.Ground, by_id: dict, now: float, tg: float) -> None:
        while (smp := self.tels.try_recv()) is not None:
            try:
                tel = msg.decode(smp.payload.to_bytes(), msg.Telemetry)
            except msg.RejectedMessage:
                continue
            lane = by_id.get(tel.id)
            if lane is None:
                continue
            lane.t_tel_rx = now
            lane.phase = tel.phase
            lane.steps, lane.late = tel.steps, tel.late_steps
            g.heard(tel.id, tel.phase, tel.reason, tg, tel.owner, tel.lease_epoch, tel.lease_tag)
            lane.tel.append(
                (tel.t, now, PHASES.index(tel.phase) if tel.phase in PHASES else -1,
                 tel.x, tel.y, tel.z, tel.vx, tel.vy, tel.vz, tel.phi, tel.theta,
                 tel.late_steps)
            )  # fmt: skip
            for tr in tel.transitions:
                lane.trans[(tr.t, tr.src, tr.dst, tr.reason)] = None

    def _truth(self, by_id: dict, now: float) -> None:
        while (smp := self.truths.try_recv()) is not None:
            try:
                vid, _ = keys.parse(smp.key_expr, self.arena)
                tr = msg.decode(smp.payload.to_bytes(), msg.Truth)
            except (ValueError, msg.RejectedMessage):
                continue
            lane = by_id.get(vid)
            if lane is None:
                continue
            lane.last_x = tr.x
            lane.truth.append(
                (tr.t, now, tr.x, tr.y, tr.z, tr.qw, tr.qx, tr.qy, tr.qz, tr.vx, tr.vy, tr.vz)
            )

    def _poses(self, by_id: dict, pending: collections.deque, hold: float) -> None:
        while (smp := self.poses.try_recv()) is not None:
            try:
                vid, _ = keys.parse(smp.key_expr, self.arena)
                p = msg.decode(smp.payload.to_bytes(), msg.MocapPose)
            except (ValueError, msg.RejectedMessage):
                continue
            lane = by_id.get(vid)
            if lane is None:
                continue
            lane.poses.append(p.t)
            pending.append((p.t + hold, lane.index, p))
