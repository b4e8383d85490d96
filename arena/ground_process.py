"""The live ground station (`arena offboard`): :class:`arena.ground.Ground` over Zenoh.

Each 2 ms tick reads as

* **inputs**: liveliness (vehicles appear and go), telemetry (what each vehicle says of itself)
  and the mocap service's batches (one per frame, every visible vehicle);
* **step**: frames into the estimator, a state update due at 10 Hz per vehicle; the stage machine
  (arena.stages) at 125 Hz; the commands due at 60 Hz per vehicle;
* **outputs**: state updates (reliable) and commands (real-time priority, dropped rather than
  queued under congestion), each through its vehicle's link model (faults), both carrying the
  station's lease; lease requests to the vehicles it does not own yet (arena.ground);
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
from channels.link import LinkedPublisher, reset_link, set_link
from channels.link import warm_up as warm_up_link
from channels.runtime import Pacer, SignalStop, freeze_gc, realtime, rt_priority, undeclare_quietly

TICK = 0.002  # s
STAGES_EVERY = 4  # ticks: the stage machine at 125 Hz is plenty (its timeouts are >= 0.5 s)
FRAMES_PER_TICK = 4096


def update_message(seq: int, u: list[float], lease: int) -> msg.StateUpdate:
    """A state update from offboard.frame_received's (x, y, z, vx, vy, vz, phi, theta, psi,
    stationary)."""
    return msg.StateUpdate(
        seq=seq, x=u[0], y=u[1], z=u[2], vx=u[3], vy=u[4], vz=u[5],
        phi=u[6], theta=u[7], psi=u[8], stationary=bool(u[9] > 0.5), lease=lease,
    )  # fmt: skip


def command_message(seq: int, c: np.ndarray, lease: int) -> msg.Command:
    """A command from (c, p, q, r, mocap_ok), stamped with the sender's clock for latency."""
    return msg.Command(
        seq=seq,
        c=float(min(max(c[0], 0.0), msg.MAX_THRUST)),
        p=float(c[1]),
        q=float(c[2]),
        r=float(c[3]),
        mocap_ok=bool(c[4] > 0.5),
        sent_ns=time.time_ns(),
        lease=lease,
    )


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
    tels = zs.queue_subscriber(session, keys.telemetry(arena, "*"), 16384)
    alive = zs.liveliness_subscriber(session, keys.alive(arena, "vehicle", "*"))
    grounds = zs.liveliness_subscriber(session, keys.alive(arena, "offboard", "*"))
    faults = fault_board.FaultBoard(session, arena, serve=True, name=f"offboard {gid}")
    token = zs.declare_alive(session, keys.alive(arena, "offboard", gid))
    warm_up(g, frames, upd, due)
    warm_up_link()

    def attach(tr: Track) -> None:
        if tr.cmd_pub is None:
            tr.cmd_pub = LinkedPublisher(zs.command_publisher(session, keys.cmd(arena, tr.vid)))
            tr.upd_pub = LinkedPublisher(zs.data_publisher(session, keys.update(arena, tr.vid)))
            tr.lease_pub = zs.data_publisher(session, keys.lease(arena, tr.vid))
            apply_faults(tr)

    def apply_faults(tr: Track) -> None:
        for ch, pub in (("cmd", tr.cmd_pub), ("data", tr.upd_pub)):
            if pub is not None:
                reset_link(pub.link)
                set_link(pub.link, **faults.table.link_state(tr.vid, ch))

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
            while (s := tels.try_recv()) is not None:
                try:
                    tel = msg.decode(s.payload.to_bytes(), msg.Telemetry)
                except msg.RejectedMessage:
                    rejected += 1
                    continue
                # a new one is discovered by its telemetry; one whose token went is heard again
                # only if its telemetry outlives the token (Ground.heard, TOKEN_GRACE)
                tr = g.heard(
                    tel.id, tel.phase, tel.reason, t, tel.owner, tel.lease_epoch, tel.lease_tag
                )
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
                    if tr.upd_pub is not None and g.owned[tr.index]:
                        seq = int(g.ob["upd_seq"][tr.index])
                        u = update_message(seq, upd[j].tolist(), g.token)
                        tr.upd_pub.put(msg.encode(u), now)
                        n_upd += 1
            if k % STAGES_EVERY == 1:
                g.update_stages(t)
            for tr, c in g.step_commands(t):
                if tr.cmd_pub is not None:
                    cm = command_message(int(g.ob["cmd_seq"][tr.index]), c, g.token)
                    tr.cmd_pub.put(msg.encode(cm), now)
                    n_cmd += 1
            for tr in g.by_index:  # delayed (degraded-link) messages that are due
                if tr.cmd_pub is not None:
                    tr.cmd_pub.pump(now)
                    tr.upd_pub.pump(now)
            if duration and t - 1.0 >= duration:
                break
    finally:
        stop.restore()
        undeclare_quietly(token, grounds)
        faults.close()
        session.close()
        print(
            f"arena offboard {gid}: stopped, {n_cmd} commands, {n_upd} updates, "
            f"{rejected} rejected",
            file=log,
            flush=True,
        )
    return 0
