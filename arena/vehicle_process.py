"""The vehicle process (`arena vehicle`): K simulated quadrocopters in real time at 800 Hz.

A thin shell around :mod:`vehicle.host`, the records and compiled calls the lockstep simulator
uses too. Each 1.25 ms step reads as

* **inputs**: the state updates that arrived since the last step (commands are latched earlier,
  as they arrive, by the subscriber's callback: a radio-receive interrupt);
* **step**: one compiled call steps every hosted vehicle (firmware, then plant);
* **outputs**: truth at 200 Hz for the mocap service and telemetry at exactly 30 Hz, each as one
  batch for all hosted vehicles (channels.keys.batch, ``<source>`` the first hosted id), and on
  the per-vehicle keys only while someone subscribes to them;
* **faults and leases**: at 20 Hz, the fault table's link state and power cuts, and the lease
  requests of ground stations (a vehicle obeys only its owner: vehicle.host.grant).

Commands and state updates come in the ground station's batches for this process and on each
vehicle's own keys (any other client), through the same checks. A payload that fails to decode
is counted in ``rejected_decode``; the firmware counts NaN,
out-of-range and stale values itself. Telemetry reports both latencies of the last command:
publish -> accepted (``cmd_accept_ms``) and publish -> the end of the first step that used it
(``cmd_latency_ms``).
"""

from __future__ import annotations

import collections
import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from arena.learnt import LearntMemory
from arena.pads import spawn_position
from channels import fault_board, keys
from channels import messages as msg
from channels import session as zs
from channels.batch import BatchSender
from channels.identity import id_number
from channels.link import LinkedPublisher, LinkSet, new_link, reset_link, set_link
from channels.link import warm_up as warm_up_link
from channels.runtime import Pacer, SignalStop, freeze_gc, realtime, rt_priority, undeclare_quietly
from vehicle import firmware, host
from vehicle.config import PROFILES, as_items
from vehicle.errormodel import ErrorDraw
from vehicle.phases import IDLE, PHASES, REASONS

TRUTH_EVERY = 4  # steps: 200 Hz
TEL_CYCLE = 80  # steps in which each vehicle sends TEL_PER_CYCLE telemetry messages
TEL_PER_CYCLE = 3  # 30 Hz per vehicle (800 Hz / 30 is not an integer)
TEL_STEPS = frozenset(j * TEL_CYCLE // TEL_PER_CYCLE for j in range(TEL_PER_CYCLE))
"""The steps of a cycle that send the telemetry batch (every hosted vehicle)."""
MATCH_EVERY = 200  # steps (0.25 s): re-check which per-vehicle keys have a subscriber
FAULT_EVERY = 40  # steps: 20 Hz
TELEMETRY_TRANSITIONS = 8  # the newest supervisor transitions carried by each telemetry message
UPDATES_PER_STEP = 256  # state updates taken into one step at most
# s: further behind than this, the schedule is re-anchored (counted) and the simulated world pauses
# for the stall. It must stay below the firmware's command timeout (50 ms): sprinting through a
# longer stall would replay it on the virtual clock with the commands that arrived meanwhile
# already drained at its start, and the firmware would see a command timeout that never happened.
RESYNC_BEHIND = 0.02


@dataclass
class Hosted:
    """Per-vehicle shell state (counters the firmware does not keep)."""

    vid: str
    index: int
    rejected_decode: int = 0
    cmd_latency_ms: float = math.nan  # last command: publish -> first step that used it
    cmd_accept_ms: float = math.inf  # last command: publish -> accepted by the firmware
    truth_seq: int = 0
    tel_seq: int = 0
    alive: bool = True
    held_cmds: int = 0  # commands that arrived during the power-on calibration
    n_transitions: int = 0
    transitions: list = field(default_factory=list)
    owner: str = ""  # the ground station whose lease it obeys
    epoch: int = 0  # leases granted since start
    tag: int = 0  # messages.lease_tag of the lease's token
    t_granted: float = -math.inf  # when (own clock)
    refused: int = 0  # lease requests refused (another owner is alive)
    firmware: str = "paper"  # its firmware profile (vehicle.config.PROFILES)


def telemetry(
    h: Hosted, fw: np.ndarray, t: float, steps: int, late: int, row: np.ndarray
) -> msg.Telemetry:
    """Vehicle h's telemetry message at time t (``row``: a TELEMETRY_ROW buffer)."""
    host.pack_telemetry(fw, h.index, t, row)
    v = dict(zip(host.TELEMETRY_ROW.fields, row[0].item(), strict=True))
    phase, n = int(v["phase"]), int(v["n_transitions"])
    reason = REASONS[int(v["reason"])]
    if phase == IDLE and not v["calibrated"]:
        reason = "calibrating"
    if n != h.n_transitions:  # the log changed: rebuild the (cached) list
        h.n_transitions = n
        h.transitions = [
            msg.Transition(t=tt, src=PHASES[a], dst=PHASES[b], reason=REASONS[r])
            for tt, a, b, r in firmware.transitions(fw[h.index])[-TELEMETRY_TRANSITIONS:]
        ]
    return msg.Telemetry(
        seq=h.tel_seq,
        id=h.vid,
        t=t,
        phase=PHASES[phase],
        reason=reason,
        x=v["x"],
        y=v["y"],
        z=v["z"],
        vx=v["vx"],
        vy=v["vy"],
        vz=v["vz"],
        phi=v["phi"],
        theta=v["theta"],
        psi=v["psi"],
        cmd_age=v["cmd_age"],
        update_age=v["update_age"],
        mocap_ok=bool(v["mocap_ok"]),
        rejected_cmd=int(v["rejected_cmd"]),
        rejected_update=int(v["rejected_update"]),
        rejected_decode=h.rejected_decode,
        stale_cmd=int(v["stale_cmd"]),
        steps=steps,
        late_steps=late,
        cmd_latency_ms=h.cmd_latency_ms,
        cmd_accept_ms=h.cmd_accept_ms,
        transitions=h.transitions,
        owner=h.owner,
        firmware=h.firmware,
        lease_epoch=h.epoch,
        lease_tag=h.tag,
        foreign=int(v["foreign"]),
    )


def truth(h: Hosted, row: list, t: float) -> msg.Truth:
    x, y, z, qw, qx, qy, qz, vx, vy, vz = row
    return msg.Truth(
        seq=h.truth_seq, t=t, x=x, y=y, z=z, qw=qw, qx=qx, qy=qy, qz=qz, vx=vx, vy=vy, vz=vz
    )


def warm_up() -> None:
    """Compile (or load from the cache) every kernel the loop calls, before the clock starts."""
    host.warm_up()
    fw, _, _, _ = host.new_fleet([(0.0, 0.0)], [1])
    msg.encode(telemetry(Hosted("v01", 0), fw, 0.0, 0, 0, host.TELEMETRY_ROW.new(1)))
    warm_up_link()


class VehicleProcess:
    """The hosted vehicles, their Zenoh declarations and the four parts of one step."""

    def __init__(
        self,
        session,
        ids: list[str],
        arena: str,
        firmware_params: dict | None,
        draws: list[ErrorDraw],
        log=sys.stderr,
        remember: bool = True,
    ):
        self.session, self.ids, self.arena, self.log = session, ids, arena, log
        k = self.k = len(ids)
        pads = [spawn_position(v) for v in ids]
        self.fw, self.fp, self.ps, self.pp = host.new_fleet(
            pads, [id_number(v) for v in ids], firmware_params, draws
        )
        self.residual_bias = [np.asarray(d.gyro_bias, dtype=float) for d in draws]
        self.uncalibrated = list(range(k))  # vehicles whose gyro has not yet taken its bias
        self.alive = np.ones(k, dtype=np.bool_)
        self.alive_all = True
        self.hosted = [
            Hosted(vid, i, firmware=PROFILES[int(self.fp["profile"][i])])
            for i, vid in enumerate(ids)
        ]
        learning = remember and bool(self.fp["learning"].any())
        self.memory = LearntMemory(arena, ids, self.fw, log) if learning else None
        self.steps = 0  # steps done (the command callback reads it for t)
        self.pending: list = []  # (hosted, sent_ns) of commands accepted since the last step
        # (index, lease, messages.UpdateRow) of the updates arrived since the last step, as the
        # subscribers' callbacks append them (a deque: appended and popped from two threads)
        self.upd_in: collections.deque = collections.deque()
        self.upds = host.UPDATE_ROW.new(UPDATES_PER_STEP)
        self.n_upd = 0
        self.truth_buf = np.zeros((k, host.TRUTH_COLS))
        self.tel_row = host.TELEMETRY_ROW.new(1)
        self.listened: list[int] = []  # vehicles whose per-vehicle truth key has a subscriber
        self.tel_listened: list[int] = []  # ... whose per-vehicle telemetry key has one
        self.batch_seq = self.tel_batch_seq = 0
        self.index = {vid: i for i, vid in enumerate(ids)}
        self.links = LinkSet()
        self.tel_links = [new_link() for _ in ids]  # data-channel faults, both ways
        self.cmd_subs, self.upd_subs, self.truth_pubs, self.tokens = [], [], [], []
        self.lease_subs = []
        self.owners_alive: set[str] = set()  # ground stations whose token is alive
        for h in self.hosted:
            self.cmd_subs.append(
                zs.callback_subscriber(session, keys.cmd(arena, h.vid), self._on_command(h))
            )
            self.upd_subs.append(
                zs.callback_subscriber(session, keys.update(arena, h.vid), self._on_update(h))
            )
            self.lease_subs.append(zs.latest_subscriber(session, keys.lease(arena, h.vid), 4))
            self.truth_pubs.append(zs.stream_publisher(session, keys.truth(arena, h.vid)))
            self.links.add(
                h.vid,
                "telemetry",
                LinkedPublisher(
                    zs.stream_publisher(session, keys.telemetry(arena, h.vid)),
                    link=self.tel_links[h.index],
                ),
            )
            self.tokens.append(zs.declare_alive(session, keys.alive(arena, "vehicle", h.vid)))
        self.tel_pubs = [self.links.get(vid, "telemetry") for vid in ids]
        source = ids[0]
        self.batch_pub = zs.stream_publisher(session, keys.batch(arena, source, "truth"))
        self.tel_batch = BatchSender(
            zs.stream_publisher(session, keys.batch(arena, source, "telemetry")),
            self._telemetry_batch,
        )
        self.batch_subs = [
            zs.callback_subscriber(session, keys.batch(arena, source, "cmd"), self._on_commands),
            zs.callback_subscriber(session, keys.batch(arena, source, "update"), self._on_updates),
        ]
        self.owner_watch = zs.liveliness_subscriber(session, keys.alive(arena, "offboard", "*"))
        powered = {h.vid: h for h in self.hosted}
        self.faults = fault_board.FaultBoard(
            session,
            arena,
            serve=False,
            local=lambda vid: vid in powered and powered[vid].alive,
            name=f"vehicle {ids[0]}",
        )

    def _on_command(self, h: Hosted):
        def on_cmd(sample) -> None:
            # Zenoh's network thread, as the sample arrives: validate and latch now, holding the
            # GIL, so never in the middle of a compiled step. t is the step that will use it.
            try:
                c = msg.decode(sample.payload.to_bytes(), msg.Command)
            except msg.RejectedMessage:
                h.rejected_decode += 1
                return
            self._latch(h, c.lease, (c.seq, c.c, c.p, c.q, c.r, c.mocap_ok), c.sent_ns)

        return on_cmd

    def _on_commands(self, sample) -> None:
        """A command batch of the ground station: each row as its vehicle's own command."""
        try:
            b = msg.decode(sample.payload.to_bytes(), msg.CommandBatch)
        except msg.RejectedMessage:
            self.hosted[0].rejected_decode += 1
            return
        for vid, row in zip(b.ids, b.rows, strict=True):
            i = self.index.get(vid)
            if i is not None:  # another process's vehicle: not addressed to us
                self._latch(self.hosted[i], b.lease, row, b.sent_ns)

    def _latch(self, h: Hosted, lease: int, row: tuple, sent_ns: int) -> None:
        """One command (messages.CommandRow) to vehicle h, from any path, latched for the next
        step if the firmware accepts it (its owner's lease, fresh, in range)."""
        i, fw = h.index, self.fw
        if not self.alive[i]:
            return  # powered off (kill fault): the radio is dead too
        if not fw["poweron_cal_done"][i]:
            h.held_cmds += 1  # calibrating on the floor: not yet
            return
        seq, c, p, q, r, mocap_ok = row
        t = self.steps * host.DT
        if host.accept_command(fw, self.fp, i, lease, seq, c, p, q, r, mocap_ok, t) and sent_ns > 0:
            h.cmd_accept_ms = (time.time_ns() - sent_ns) / 1e6
            self.pending.append((h, sent_ns))  # after the latch: see step()

    def _on_update(self, h: Hosted):
        def on_update(sample) -> None:
            try:
                u = msg.decode(sample.payload.to_bytes(), msg.StateUpdate)
            except msg.RejectedMessage:
                h.rejected_decode += 1
                return
            if self.alive[h.index]:
                row = (u.seq, u.x, u.y, u.z, u.vx, u.vy, u.vz, u.phi, u.theta, u.psi, u.stationary)
                self.upd_in.append((h.index, u.lease, row))

        return on_update

    def _on_updates(self, sample) -> None:
        """An update batch of the ground station: each row queued for its vehicle's next step."""
        try:
            b = msg.decode(sample.payload.to_bytes(), msg.UpdateBatch)
        except msg.RejectedMessage:
            self.hosted[0].rejected_decode += 1
            return
        for vid, row in zip(b.ids, b.rows, strict=True):
            i = self.index.get(vid)
            if i is not None and self.alive[i]:
                self.upd_in.append((i, b.lease, row))

    # ------------------------------------------------------------------------ one step
    def inputs(self) -> None:
        """The state updates arrived for the live vehicles into the step's update rows."""
        n = 0
        upds, q, alive = self.upds, self.upd_in, self.alive
        while q and n < UPDATES_PER_STEP:
            i, lease, (seq, x, y, z, vx, vy, vz, phi, theta, psi, still) = q.popleft()
            if not alive[i]:
                continue
            row = upds[n]
            row["index"] = i
            row["lease"] = lease
            row["seq"] = seq
            row["x"], row["y"], row["z"] = x, y, z
            row["vx"], row["vy"], row["vz"] = vx, vy, vz
            row["phi"], row["theta"], row["psi"] = phi, theta, psi
            row["stationary"] = still
            n += 1
        self.n_upd = n

    def step(self, t: float) -> None:
        """One compiled step of every hosted vehicle at time t."""
        # commands latched before this swap are used by this step; one latched in between (the
        # callback appends after latching) counts for the next step: never early
        used, self.pending = self.pending, []
        host.step_hosted(self.fw, self.fp, self.ps, self.pp, self.alive, t, self.upds, self.n_upd)
        if used:
            now_ns = time.time_ns()
            for h, sent_ns in used:
                h.cmd_latency_ms = (now_ns - sent_ns) / 1e6
        self.steps += 1

    def outputs(self, now: float, late: int) -> None:
        """Truth at 200 Hz, telemetry at 30 Hz per vehicle, delayed messages that are due."""
        steps, alive = self.steps, self.alive
        if steps % TRUTH_EVERY == 0:
            self._truth(steps * host.DT)  # the rows are the state at the end of this step
            if self.uncalibrated:
                # the power-on calibration is over: from now on the gyro reads its residual bias
                for i in [j for j in self.uncalibrated if self.fw["poweron_cal_done"][j]]:
                    self.pp["gyro_bias"][i] = self.residual_bias[i]
                    self.uncalibrated.remove(i)
        if steps % MATCH_EVERY == 1:
            self.listened = [
                i for i in range(self.k) if alive[i] and zs.matching(self.truth_pubs[i])
            ]
            self.tel_listened = [
                i for i in range(self.k) if zs.matching(self.tel_pubs[i].publisher)
            ]
        if steps % TEL_CYCLE in TEL_STEPS:
            self._telemetry((steps - 1) * host.DT, steps, late, now)
        self.tel_batch.flush(now)  # this step's rows, and delayed (degraded-link) ones now due
        self.links.pump(now)

    def _telemetry(self, t: float, steps: int, late: int, now: float) -> None:
        """Every live vehicle's telemetry: into the batch, and on its own key if someone
        listens."""
        tels = {}
        for h in self.hosted:
            if self.alive[h.index]:
                h.tel_seq += 1
                tel = tels[h.index] = telemetry(h, self.fw, t, steps, late, self.tel_row)
                self.tel_batch.add(h.vid, tel, self.tel_links[h.index], now)
        for i in self.tel_listened:
            if i in tels:
                self.tel_pubs[i].put(msg.encode(tels[i]), now)

    def _telemetry_batch(self, ids: list[str], rows: list[msg.Telemetry], made_ns: int) -> bytes:
        self.tel_batch_seq += 1
        return msg.encode(msg.TelemetryBatch(seq=self.tel_batch_seq, rows=rows))

    def _truth(self, t_state: float) -> None:
        host.pack_truth(self.ps, self.truth_buf)
        self.batch_seq += 1
        if self.alive_all:
            rows, bids = self.truth_buf.tolist(), self.ids
        else:
            live = np.flatnonzero(self.alive)
            rows, bids = self.truth_buf[live].tolist(), [self.ids[i] for i in live]
        if bids:
            batch = msg.TruthBatch(seq=self.batch_seq, t=t_state, ids=bids, rows=rows)
            self.batch_pub.put(msg.encode(batch))
        for i in self.listened:  # the per-vehicle keys, for whoever listens to them
            if self.alive[i]:
                h = self.hosted[i]
                h.truth_seq += 1
                row = self.truth_buf[i].tolist()
                self.truth_pubs[i].put(msg.encode(truth(h, row, t_state)))

    def leases(self) -> None:
        """Ground stations coming and going, and their lease requests (messages.Lease)."""
        zs.track_alive(self.owner_watch, self.arena, self.owners_alive)
        for h, sub in zip(self.hosted, self.lease_subs, strict=True):
            while (s := sub.try_recv()) is not None:
                try:
                    req = msg.decode(s.payload.to_bytes(), msg.Lease)
                except msg.RejectedMessage:
                    h.rejected_decode += 1
                    continue
                self._lease(h, req)

    def _lease(self, h: Hosted, req: msg.Lease) -> None:
        if int(self.fw["lease"][h.index]) == req.token:
            return  # its lease already
        now = self.steps * host.DT
        silent = now - max(float(self.fw["t_cmd"][h.index]), h.t_granted) > msg.LEASE_TIMEOUT
        if not (not h.owner or req.take_over or h.owner not in self.owners_alive or silent):
            h.refused += 1
            return
        was = h.owner
        h.owner = req.owner
        h.epoch += 1
        h.tag = msg.lease_tag(req.token)
        h.t_granted = now
        host.grant(self.fw, h.index, req.token)
        how = f"taken over from {was}" if was and req.take_over else "granted"
        print(
            f"arena vehicle: {h.vid} lease {h.epoch} {how}: owner {h.owner}",
            file=self.log,
            flush=True,
        )

    def apply_faults(self, t: float) -> None:
        """The fault table's verdict on every hosted vehicle: its telemetry link (a data-channel
        fault cuts both ways) and its power."""
        table = self.faults.table
        for h in self.hosted:
            link = self.tel_links[h.index]  # the batch's row and the vehicle's own key
            reset_link(link)
            set_link(link, **table.link_state(h.vid, "data"))
            killed = table.any("kill", h.vid)
            if h.alive == killed:  # power cut, or the cut cleared / expired
                self._power(h, on=not killed, t=t)

    def _power(self, h: Hosted, on: bool, t: float) -> None:
        i = h.index
        h.alive = self.alive[i] = on
        self.alive_all = bool(self.alive.all())
        if not on:
            host.power_off(self.fw, i)
            self.tokens[i].undeclare()
            if i in self.uncalibrated:
                self.uncalibrated.remove(i)
            print(f"arena vehicle: {h.vid} killed by fault", file=self.log, flush=True)
            return
        host.power_on(self.fw, self.ps, self.pp, i, t)
        self.uncalibrated.append(i)
        h.held_cmds, h.n_transitions, h.transitions = 0, -1, []
        h.cmd_latency_ms, h.cmd_accept_ms = math.nan, math.inf
        self.tokens[i] = zs.declare_alive(self.session, keys.alive(self.arena, "vehicle", h.vid))
        x, y, _ = self.ps["pos"][i].tolist()
        print(
            f"arena vehicle: {h.vid} powered on again at ({x:+.2f}, {y:+.2f})",
            file=self.log,
            flush=True,
        )

    def close(self) -> None:
        undeclare_quietly(*(tok for i, tok in enumerate(self.tokens) if self.alive[i]))
        undeclare_quietly(self.owner_watch)
        self.faults.close()


def run(
    ids: list[str],
    connect: list[str] | None,
    arena: str = "fma",
    duration: float = 0.0,
    listen: list[str] | None = None,
    log=sys.stderr,
    firmware_params: dict | None = None,
    draws: list[ErrorDraw] | None = None,
    credential=None,
    remember: bool = True,
) -> int:
    """Run the hosted vehicles until SIGINT/SIGTERM (or ``duration`` s, if > 0).

    ``firmware_params`` overrides FIRMWARE_PARAMS fields (e.g. ``cmd_timeout``) for every vehicle;
    ``draws`` is each vehicle's error model and drawn errors (vehicle.errormodel.draw_fleet, or a
    live campaign's per-trial draws); None flies the ideal plant. A field's value may be one per
    vehicle (a list). ``remember``: an aided vehicle's learner starts from, and keeps, what it
    learnt in earlier flights of its id (arena.learnt).
    """
    warm_up()
    draws = draws or [ErrorDraw() for _ in ids]
    priority = rt_priority()
    realtime(priority // 2)  # Zenoh's threads, started now, inherit this (below the loop's)
    session = zs.open_session(connect=connect, listen=listen, credential=credential)
    taken = [v for v in ids if zs.alive_keys(session, keys.alive(arena, "vehicle", v), 2.0)]
    if taken:
        session.close()
        print(
            f"arena vehicle: error: {taken[0]} is already alive in arena {arena}: "
            "one vehicle, one process",
            file=log,
            flush=True,
        )
        return 2
    vp = VehicleProcess(session, ids, arena, firmware_params, draws, log, remember)
    stop = SignalStop()
    freeze_gc()  # a full collection would outlast the command timeout
    sched = realtime(priority)
    pacer = Pacer(host.DT, resync=RESYNC_BEHIND)
    name = ids[0] if len(ids) == 1 else f"{ids[0]}..{ids[-1]}"
    print(
        f"arena vehicle {name}: {', '.join(ids)} on {connect or listen} (arena {arena}, {sched})",
        file=log,
        flush=True,
    )
    models = sorted({" ".join(as_items(d.model)) or "ideal" for d in draws})
    print(f"arena vehicle {name}: plant model: {' | '.join(models)}", file=log, flush=True)
    try:
        while not stop.flag:
            now = pacer.tick()
            t = vp.steps * host.DT
            vp.inputs()
            vp.step(t)
            vp.outputs(now, pacer.late)
            if vp.steps % FAULT_EVERY == 0:
                vp.leases()
                if vp.faults.poll():
                    vp.apply_faults(t)
                if vp.memory is not None:
                    vp.memory.save()
            if duration and t >= duration:
                break
    finally:
        # what the learners identified first, while a second SIGTERM (the supervisor's) still
        # only sets the flag: the default handler would kill the process mid-write
        if vp.memory is not None:
            vp.memory.save(force=True)
        stop.restore()
        vp.close()
        session.close()
        n = max(vp.steps, 1)
        print(
            f"arena vehicle {name}: stopped after {vp.steps} steps, {pacer.late} late "
            f"({100.0 * pacer.late / n:.2f} %), {pacer.resyncs} resyncs",
            file=log,
            flush=True,
        )
    return 0
