"""The live ground station (`arena offboard`): :class:`arena.ground.Ground` over Zenoh.

Each 2 ms tick reads as

* **inputs**: liveliness (vehicles appear and go), the vehicle processes' telemetry batches
  (what each vehicle says of itself) and the mocap service's batches (one per frame, every
  visible vehicle);
* **step**: frames into the estimator, a state update due at 10 Hz per vehicle; the stage machine
  (arena.stages) at 125 Hz; the commands due at 60 Hz per vehicle;
* **outputs**: per vehicle process, one batch of the state updates (reliable) and one of the
  commands (real-time priority, dropped rather than queued under congestion) due in this tick,
  each row through its vehicle's link model (faults), both carrying the station's lease; lease
  requests to the vehicles it does not own yet (arena.ground);
* **faults**: the fault table's link state of every vehicle.

The station's identity is ``--id`` (its token alive/offboard/<id>): one that is already alive
refuses to start, and so does any second ground station of the arena unless ``--take-over``,
which takes every vehicle from the station that owns it.

``MissionSpec.feedforward`` is the drag the controller feeds forward for every vehicle (`arena
offboard --model`: the model the fleet flies), as the simulator does.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

from arena.ground import Ground, MissionSpec, Track, warm_up
from channels import fault_board, keys
from channels import messages as msg
from channels import session as zs
from channels.batch import BatchSender
from channels.link import new_link, reset_link, set_link
from channels.link import warm_up as warm_up_link
from channels.runtime import Pacer, SignalStop, freeze_gc, realtime, rt_priority, undeclare_quietly

TICK = 0.002  # s
STAGES_EVERY = 4  # ticks: the stage machine at 125 Hz is plenty (its timeouts are >= 0.5 s)
FRAMES_PER_TICK = 4096
STUCK_AFTER = 10.0  # s on the floor, not taken off: say what it waits for (once per stay)


def update_row(seq: int, u: list[float]) -> tuple:
    """A state-update row (messages.UpdateRow) from offboard.frame_received's (x, y, z, vx, vy,
    vz, phi, theta, psi, stationary)."""
    return (seq, u[0], u[1], u[2], u[3], u[4], u[5], u[6], u[7], u[8], bool(u[9] > 0.5))


def command_row(seq: int, c: np.ndarray) -> tuple:
    """A command row (messages.CommandRow) from (c, p, q, r, mocap_ok)."""
    c0, p, q, r, ok = c.tolist()
    return (seq, min(max(c0, 0.0), msg.MAX_THRUST), p, q, r, ok > 0.5)


def update_message(seq: int, u: list[float], lease: int) -> msg.StateUpdate:
    """A state update on a vehicle's own key (a live campaign's ground station sends these)."""
    _, x, y, z, vx, vy, vz, phi, theta, psi, still = update_row(seq, u)
    return msg.StateUpdate(
        seq=seq, x=x, y=y, z=z, vx=vx, vy=vy, vz=vz, phi=phi, theta=theta, psi=psi,
        stationary=still, lease=lease,
    )  # fmt: skip


def command_message(seq: int, c: np.ndarray, lease: int) -> msg.Command:
    """A command on a vehicle's own key, stamped with the sender's clock for latency."""
    _, c0, p, q, r, ok = command_row(seq, c)
    return msg.Command(
        seq=seq, c=c0, p=p, q=q, r=r, mocap_ok=ok, sent_ns=time.time_ns(), lease=lease
    )


class Outbox:
    """The station's batches to one vehicle process: commands and state updates."""

    def __init__(self, session, arena: str, source: str, lease: int):
        self.n_cmd = self.n_upd = 0  # batches sent: their sequence numbers

        def commands(ids: list[str], rows: list, made_ns: int) -> bytes:
            self.n_cmd += 1  # sent_ns: the sender's clock, for latency measurement only
            b = msg.CommandBatch(self.n_cmd, ids, rows, sent_ns=made_ns, lease=lease)
            return msg.encode(b)

        def updates(ids: list[str], rows: list, made_ns: int) -> bytes:
            self.n_upd += 1
            return msg.encode(msg.UpdateBatch(self.n_upd, ids, rows, lease=lease))

        pub = zs.command_publisher(session, keys.batch(arena, source, "cmd"))
        self.cmd = BatchSender(pub, commands)
        self.upd = BatchSender(
            zs.data_publisher(session, keys.batch(arena, source, "update")), updates
        )

    def flush(self, now: float) -> None:
        self.upd.flush(now)
        self.cmd.flush(now)

    def undeclare(self) -> None:
        self.cmd.undeclare()
        self.upd.undeclare()


def other_grounds(session, arena: str) -> list[str]:
    """The ids of the ground stations alive in the arena."""
    found = zs.alive_keys(session, keys.alive(arena, "offboard", "*"), 2.0)
    return sorted(keys.parse_alive(k, arena)[1] for k in found)


def ground_id(requested: str | None, take_over: bool, alive: list[str]) -> str:
    """This station's id: ``requested``, else ``ground`` (``ground-<pid>`` when taking over
    from a live ``ground``)."""
    if requested:
        return requested
    return "ground" if not (take_over and "ground" in alive) else f"ground-{os.getpid()}"


def run(
    connect,
    arena: str = "fma",
    spec: MissionSpec | None = None,
    duration: float = 0.0,
    listen=None,
    log=sys.stderr,
    credential=None,
    ground: str | None = None,
    take_over: bool = False,
) -> int:
    spec = spec or MissionSpec()
    frames = np.zeros((FRAMES_PER_TICK, 9))
    upd = np.zeros((FRAMES_PER_TICK, 10))
    due = np.zeros(FRAMES_PER_TICK, dtype=np.bool_)
    priority = rt_priority()
    realtime(priority // 2)  # Zenoh's threads inherit it: commands leave without queueing
    session = zs.open_session(connect=connect, listen=listen, credential=credential)
    alive_now = other_grounds(session, arena)
    gid = ground_id(ground, take_over, alive_now)
    refuse = ""
    if alive_now and not take_over:
        refuse = (
            f"arena {arena} already has a ground station ({', '.join(alive_now)}): stop it, "
            "or start this one with --take-over"
        )
    elif gid in alive_now:
        refuse = f"ground station {gid!r} is already alive in arena {arena}: choose another --id"
    if refuse:
        session.close()
        print(f"arena offboard: error: {refuse}", file=log, flush=True)
        return 2
    g = Ground(spec, owner=gid, take_over=take_over)
    # the mocap service's batches, not the per-vehicle keys: one decode per frame, and no
    # subscriber on the per-vehicle keys, so the mocap service does not publish them for us
    poses = zs.queue_subscriber(session, keys.batch(arena, keys.MOCAP_SOURCE, "mocap"), 4096)
    # the vehicle processes' batches, not the per-vehicle keys, which they publish only for
    # whoever subscribes to them
    tels = zs.queue_subscriber(session, keys.batch(arena, "*", "telemetry"), 4096)
    alive = zs.liveliness_subscriber(session, keys.alive(arena, "vehicle", "*"))
    grounds = zs.liveliness_subscriber(session, keys.alive(arena, "offboard", "*"))
    faults = fault_board.FaultBoard(session, arena, serve=True, name=f"offboard {gid}")
    token = zs.declare_alive(session, keys.alive(arena, "offboard", gid))
    warm_up(g, frames, upd, due)
    warm_up_link()

    outboxes: dict[str, Outbox] = {}  # vehicle process (source) -> its batches

    def attach(tr: Track) -> None:
        if tr.lease_pub is None:
            tr.cmd_link, tr.upd_link = new_link(), new_link()
            tr.lease_pub = zs.data_publisher(session, keys.lease(arena, tr.vid))
            apply_faults(tr)

    def outbox(source: str) -> Outbox:
        box = outboxes.get(source)
        if box is None:
            box = outboxes[source] = Outbox(session, arena, source, g.token)
        return box

    def apply_faults(tr: Track) -> None:
        for ch, link in (("cmd", tr.cmd_link), ("data", tr.upd_link)):
            if link is not None:
                reset_link(link)
                set_link(link, **faults.table.link_state(tr.vid, ch))

    stop = SignalStop()
    freeze_gc()
    realtime(priority // 2)  # below the vehicles' 800 Hz loops
    pacer = Pacer(TICK)
    n_cmd = n_upd = rejected = 0
    owners: dict[str, str] = {}  # vehicles another live station owns, as last reported
    print(
        f"arena offboard {gid}: mission {spec.kind} on {connect or listen} (arena {arena}, drag "
        f"feed-forward {spec.feedforward[0]:g} /s, {spec.feedforward[1]:g} /m"
        f"{', taking over' if take_over else ''})",
        file=log,
        flush=True,
    )
    losses: dict[str, int] = {}  # times each vehicle was found out of control, as last told
    try:
        while not stop.flag:
            now = pacer.tick()
            k = pacer.k
            t = now - pacer.t0 + 1.0  # offboard clock (> 0 so t_next_* start due)
            # ------------------------------------------------------------ inputs
            if k % 10 == 1:
                while (s := alive.try_recv()) is not None:
                    try:
                        _, vid = keys.parse_alive(s.key_expr, arena)
                    except ValueError:
                        continue
                    if zs.is_put(s):
                        attach(g.add(vid, t))
                    else:
                        g.remove(vid, t)
                zs.track_alive(grounds, arena, g.grounds_alive)
                if faults.poll():
                    for tr in g.by_index:
                        apply_faults(tr)
                for tr, lease in g.lease_requests(t):
                    if tr.lease_pub is not None:
                        tr.lease_pub.put(msg.encode(lease))
                now_owned = g.others()
                for vid in sorted(now_owned.keys() - owners.keys()):
                    print(
                        f"arena offboard {gid}: {vid} is owned by {now_owned[vid]}: not "
                        "commanding it (--take-over takes it)",
                        file=log,
                        flush=True,
                    )
                owners = now_owned
                for tr in g.by_index:  # the stage machine judged one out of control: say so
                    lost = int(g.gs["losses"][tr.index])
                    if lost > losses.get(tr.vid, 0):
                        x, y, z = g.ob["pos"][tr.index]
                        speed = float(np.linalg.norm(g.ob["vel"][tr.index]))
                        print(
                            f"arena offboard {gid}: {tr.vid} out of control (outside the arena "
                            f"volume or too fast: {speed:.1f} m/s at ({x:+.2f}, {y:+.2f}, "
                            f"{z:+.2f})): left to its fail-safe, down until powered on",
                            file=log,
                            flush=True,
                        )
                    losses[tr.vid] = lost
                if k % 500 == 1:
                    for tr, why in g.stuck(t, STUCK_AFTER):
                        print(f"arena offboard {gid}: {tr.vid} waits on the floor: {why}",
                              file=log, flush=True)  # fmt: skip
            while (s := tels.try_recv()) is not None:
                try:
                    source = keys.parse_batch(s.key_expr, arena)[0]
                    tb = msg.decode(s.payload.to_bytes(), msg.TelemetryBatch)
                except (ValueError, msg.RejectedMessage):
                    rejected += 1
                    continue
                for tel in tb.rows:
                    # a new one is discovered by its telemetry; one whose token went is heard
                    # again only if its telemetry outlives the token (Ground.heard, TOKEN_GRACE)
                    tr = g.heard(
                        tel.id, tel.phase, tel.reason, t, tel.owner, tel.lease_epoch,
                        tel.lease_tag, source,
                    )  # fmt: skip
                    if tr is not None:
                        attach(tr)
            n = 0
            tracks = g.tracks
            while n < FRAMES_PER_TICK - 256 and (s := poses.try_recv()) is not None:
                try:
                    pb = msg.decode(s.payload.to_bytes(), msg.MocapBatch)
                except msg.RejectedMessage:
                    rejected += 1
                    continue
                t_caps = msg.capture_times(pb)  # when each row's truth was valid
                for j, vid in enumerate(pb.ids):
                    tr = tracks.get(vid)
                    if tr is None or not tr.present:
                        continue
                    f = frames[n]
                    f[0] = tr.index
                    f[1] = t_caps[j]
                    f[2:9] = pb.rows[j]
                    n += 1
                    if n >= FRAMES_PER_TICK:
                        break
            # ------------------------------------------------------------ step and outputs
            if n:  # frames in -> state updates out (10 Hz each)
                g.ingest(frames, n, t, upd, due)
                for j in np.flatnonzero(due[:n]):
                    tr = g.by_index[int(frames[j, 0])]
                    if tr.source and g.owned[tr.index]:
                        row = update_row(int(g.ob["upd_seq"][tr.index]), upd[j].tolist())
                        outbox(tr.source).upd.add(tr.vid, row, tr.upd_link, now)
                        n_upd += 1
            if k % STAGES_EVERY == 1:
                g.update_stages(t)
            for tr, c in g.step_commands(t):
                if tr.source:
                    row = command_row(int(g.ob["cmd_seq"][tr.index]), c)
                    outbox(tr.source).cmd.add(tr.vid, row, tr.cmd_link, now)
                    n_cmd += 1
            for box in outboxes.values():  # this tick's rows and delayed ones now due
                box.flush(now)
            if duration and t - 1.0 >= duration:
                break
    finally:
        stop.restore()
        undeclare_quietly(token, grounds, *outboxes.values())
        faults.close()
        session.close()
        print(
            f"arena offboard {gid}: stopped, {n_cmd} commands, {n_upd} updates, "
            f"{rejected} rejected, {g.foreign_rows} refused (from another vehicle process)",
            file=log,
            flush=True,
        )
    return 0
