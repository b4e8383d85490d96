"""The vehicle process: K simulated quadrocopters (plant + firmware) in real time at 800 Hz.

The loop is the thin shell of principle 3 around the very functions the lockstep simulator runs
(:func:`vehicle.onboard.cycle`, :func:`vehicle.firmware.receive_command` / ``receive_update``):

* every 1.25 ms against ``time.monotonic`` (sleep to the next deadline; a step that starts more than
  one period after its deadline is *late* and counted);
* a command is decoded and handed to the firmware's ``receive_command`` (validation and latch) in
  the subscriber's callback as it arrives, as a radio-receive interrupt does on a real vehicle; the
  next step uses it. State updates are drained from a Zenoh ring handler at each step. Both decode
  with :func:`channels.messages.decode` (a payload that fails is counted in ``rejected_decode``);
  the firmware counts NaN / out-of-range / stale values itself. Telemetry reports both latencies
  of the last command: publish -> accepted (``cmd_accept_ms``) and publish -> the end of the first
  step that used it (``cmd_latency_ms``, which adds the wait for that step);
* one compiled call steps every hosted vehicle (inputs in, firmware, plant);
* truth pose at 200 Hz for the mocap service as ONE :class:`~channels.messages.TruthBatch` per tick
  for all hosted vehicles (one Zenoh put, not K); the per-vehicle truth keys are still published,
  but only while some subscriber (the dashboard, a test, a campaign recorder) matches them;
* telemetry at exactly 30 Hz per vehicle (staggered over the steps), one liveliness token each.

Vehicles power on resting on the floor, idle, and calibrate their gyros for 2 s (Sec. V-B); commands
that arrive before the calibration ends are not applied. Zenoh is imported only by :func:`run`.

The plant flies an error model (a campaign's ``[vehicle]`` table, arena.campaign.spec.Vehicle,
mapped by :func:`arena.errormodel.set_plant` exactly as the simulator maps it): drag, hub height,
inflow, motor lag, gyro noise, and per-vehicle draws of thrust factors and residual gyro bias. The
drawn bias is what the power-on calibration leaves behind (the simulator's trials start calibrated
with exactly that error), so the plant's gyro takes it only once that calibration has finished.

A ``kill`` fault cuts a vehicle's power: the firmware stops, telemetry and truth stop, the
liveliness token goes, and the plant falls under gravity with the motors spinning down, onto the
floor. When the fault is cleared or expires, the vehicle powers on again where it lies: fresh
firmware (a new power-on calibration), level on the floor, a new token, telemetry again.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import socket
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from arena.errormodel import (
    IDEAL_VEHICLE,
    Vehicle,
    as_items,
    draw_errors,
    set_plant,
    vehicle_seed,
)
from arena.lifecycle import SignalStop, freeze_gc, undeclare_quietly
from channels import messages as msg
from vehicle import firmware, plant
from vehicle.jit import jit
from vehicle.onboard import cycle
from vehicle.phases import IDLE, PHASES, REASONS
from vehicle.rng import seed_state

DT = 1.25e-3
TRUTH_EVERY = 4  # steps: 200 Hz
TELEMETRY_HZ = 30  # per vehicle: 3 messages every 80 steps (800 Hz / 30 is not an integer)
TEL_CYCLE = 80  # steps in which each vehicle sends TEL_PER_CYCLE telemetry messages
TEL_PER_CYCLE = 3
MATCH_EVERY = 200  # steps (0.25 s): re-check which per-vehicle truth keys have a subscriber
FAULT_EVERY = 40  # steps: 20 Hz
TELEMETRY_TRANSITIONS = 8
RT_PRIORITY = int(os.environ.get("ARENA_RT_PRIORITY", "10"))  # SCHED_FIFO priority, 0: off
# s: further behind than this, the schedule is re-anchored (counted) and the simulated world pauses
# for the stall. It must stay below the firmware's command timeout (50 ms): sprinting through a
# longer stall would replay it on the virtual clock with the commands that arrived meanwhile
# already drained at its start, and the firmware would see a command timeout that never happened.
RESYNC_BEHIND = 0.02

# inbox rows: (vehicle index, seq, 10 values, flag)
UPD_COLS = 13  # idx, seq, x, y, z, vx, vy, vz, phi, theta, psi, stationary, unused
INBOX = 256


# ----------------------------------------------------------------------------------- identities


def hosted_ids(first: str, count: int = 1) -> list[str]:
    """The ids of K hosted vehicles derived from the first: v01, count 3 -> v01, v02, v03."""
    if count < 1:
        raise ValueError("count must be >= 1")
    m = re.fullmatch(r"(.*?)(\d+)", first)
    if m is None:
        return [first] if count == 1 else [f"{first}-{i + 1:02d}" for i in range(count)]
    prefix, num = m.groups()
    width = len(num)
    return [f"{prefix}{int(num) + i:0{width}d}" for i in range(count)]


ID_OFFSET_ENV = "ARENA_ID_OFFSET"


def auto_id(hostname: str | None = None, resolve: bool = True, offset: int | None = None) -> str:
    """An id for ``--id auto``, distinct per container without hand editing.

    Docker Compose names replicas ``<project>-<service>-<n>``, and its embedded DNS server answers
    the reverse (PTR) lookup of a container's own address with that name, so replica n becomes
    ``v<n>`` (two digits) — ``docker compose up --scale vehicle=12`` gives v01..v12. The lookup asks
    the resolver of /etc/resolv.conf directly (``gethostbyaddr`` would read /etc/hosts, which
    only knows the container id). Failing that, a hostname ending in digits gives ``v<digits>``,
    anything else the sanitised hostname itself (a container id is unique).

    Replica numbers restart at 1 on every host, so ``offset`` (default: the ``ARENA_ID_OFFSET``
    environment variable, else 0; 0..9999) is added to n: with 16, a second host's replicas are
    v17, v18, ... (docker/compose.vehicles.yaml sets it). The sanitised-hostname fallback has no
    number and ignores it.
    """
    host = hostname or socket.gethostname()
    if offset is None:
        raw = os.environ.get(ID_OFFSET_ENV, "").strip() or "0"
        if not re.fullmatch(r"\d{1,4}", raw):
            raise ValueError(f"{ID_OFFSET_ENV}={raw!r}: expected an integer in 0..9999")
        offset = int(raw)
    if resolve:
        name = _replica_name(host)
        m = re.fullmatch(r".*-(\d+)", name.split(".")[0]) if name else None
        if m:
            return f"v{int(m.group(1)) + offset:02d}"
    m = re.fullmatch(r"[A-Za-z_\-]*?-?(\d+)", host)
    if m:
        return f"v{int(m.group(1)) + offset:02d}"
    clean = re.sub(r"[^A-Za-z0-9_\-]", "-", host)[:64].strip("-")
    return clean or "v01"


def _replica_name(host: str, timeout: float = 1.0) -> str:
    """PTR name of this host's address from the configured DNS server, or ""."""
    try:
        addr = socket.gethostbyname(host)
        if addr.startswith("127."):
            return ""
        ns = None
        with open("/etc/resolv.conf") as f:
            for line in f:
                parts = line.split()
                if len(parts) >= 2 and parts[0] == "nameserver":
                    ns = parts[1]
                    break
        if ns is None:
            return ""
        return _ptr_query(ns, addr, timeout)
    except (OSError, ValueError):
        return ""


def _ptr_query(ns: str, addr: str, timeout: float) -> str:
    """A minimal DNS PTR query (RFC 1035) over UDP: the first answer's name, or ""."""
    import struct

    qname = ".".join(reversed(addr.split("."))) + ".in-addr.arpa"
    qid = os.getpid() & 0xFFFF
    q = struct.pack(">HHHHHH", qid, 0x0100, 1, 0, 0, 0)
    q += b"".join(bytes([len(p)]) + p.encode() for p in qname.split(".")) + b"\0"
    q += struct.pack(">HH", 12, 1)  # PTR, IN
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout)
        s.sendto(q, (ns, 53))
        data, _ = s.recvfrom(2048)
    rid, flags, qd, an = struct.unpack(">HHHH", data[:8])
    if rid != qid or an == 0 or flags & 0x000F:
        return ""

    def name_at(off: int) -> tuple[str, int]:
        labels, jumped, end = [], False, off
        for _ in range(64):
            n = data[off]
            if n == 0:
                off += 1
                break
            if n & 0xC0 == 0xC0:
                if not jumped:
                    end = off + 2
                jumped = True
                off = ((n & 0x3F) << 8) | data[off + 1]
                continue
            labels.append(data[off + 1 : off + 1 + n].decode(errors="replace"))
            off += 1 + n
        return ".".join(labels), (end if jumped else off)

    off = 12
    for _ in range(qd):
        _, off = name_at(off)
        off += 4
    _, off = name_at(off)  # answer owner name
    rtype, _, _, rdlen = struct.unpack(">HHIH", data[off : off + 10])
    if rtype != 12:
        return ""
    name, _ = name_at(off + 10)
    return name


def id_number(vid: str) -> int:
    """The trailing number of an id (v07 -> 7), else a stable hash."""
    m = re.search(r"(\d+)$", vid)
    if m:
        return int(m.group(1))
    return int.from_bytes(hashlib.sha1(vid.encode()).digest()[:4], "little")


def spawn_position(vid: str) -> tuple[float, float]:
    """Where a vehicle powers on: a 4 x 4 grid of 2 m pitch, then the same grid offset by 1 m
    (32 pads inside the 10 x 10 m arena); v01 on the first pad."""
    j = (id_number(vid) - 1) % 32
    layer, j = divmod(j, 16)
    x = -3.0 + 2.0 * (j % 4) + layer
    y = -3.0 + 2.0 * (j // 4) + layer
    return x, y


# ------------------------------------------------------------------------------------- kernels


@jit
def step_hosted(fw, fp, ps, pp, alive, t, upds, n_upd) -> None:
    """State updates in (validated and counted by the firmware), then one onboard cycle per live
    vehicle. Commands do not pass here: :func:`accept_command` latches them on arrival.

    One compiled call for all hosted vehicles: passing whole arrays costs ~1 us, single records ~10.
    """
    for j in range(n_upd):
        i = int(upds[j, 0])
        u = upds[j]
        firmware.receive_update(
            fw[i], fp[i], int(u[1]), u[2], u[3], u[4], u[5], u[6], u[7], u[8], u[9], u[10],
            u[11] > 0.5, t,
        )  # fmt: skip
    for i in range(fw.shape[0]):
        if alive[i]:
            cycle(fw[i], fp[i], ps[i], pp[i], t)
        else:  # power cut (kill fault): no firmware, the plant falls with f_cmd held at zero
            plant.step(ps[i], pp[i], fw[i].f_cmd, t, fp[i].dt)


@jit
def accept_command(fw, fp, i, seq, c, p, q, r, mocap_ok, t) -> bool:
    """firmware.receive_command for hosted vehicle i, called on a command's arrival (arrays and an
    index in: a Python call with record views would cost ~10 us instead of ~1)."""
    return firmware.receive_command(fw[i], fp[i], seq, c, p, q, r, mocap_ok, t)


Errors = tuple[Vehicle, np.ndarray, np.ndarray]  # (model, residual gyro bias (3,), gamma (4,))


def draw_fleet(ids: list[str], model: Vehicle = IDEAL_VEHICLE, seed: int = 0) -> list[Errors]:
    """Per vehicle: the model and its own draw of gyro bias and thrust factors, seeded by
    (``seed``, vehicle id) — the same vehicle gets the same errors whichever process hosts it."""
    return [(model, *draw_errors(vehicle_seed(seed, vid), model)) for vid in ids]


def new_fleet(
    ids: list[str],
    firmware_params: dict | None = None,
    errors: list[Errors] | None = None,
    **plant_params,
) -> tuple[np.ndarray, ...]:
    """(fw, fp, ps, pp) for vehicles powered on, resting on their pads, idle.

    ``errors`` (one per id, default the ideal vehicle) fills each PLANT_PARAMS row as the simulator
    does, except the gyro bias, which stays zero: :func:`run` applies it once the power-on
    calibration is over (the bias is the calibration's residual)."""
    k = len(ids)
    fw, fp = firmware.new(k, **(firmware_params or {}))
    pp = plant.PLANT_PARAMS.new(k, **plant_params)
    for i, (v, _bias, gamma) in enumerate(errors or []):
        set_plant(pp[i], v, np.zeros(3), gamma)
    ps = plant.hover_state(k, 0.0)
    ps["on_floor"] = True
    for i, vid in enumerate(ids):
        x, y = spawn_position(vid)
        ps["pos"][i] = (x, y, 0.0)
        ps["rng"][i] = seed_state(id_number(vid) & 0x7FFFFFFF, 1)
    return fw, fp, ps, pp


def power_off(fw: np.ndarray, i: int) -> None:
    """Cut vehicle i's power: the firmware stops where it is and the motors get no command (the
    plant keeps their lag, so they spin down, and then falls: :func:`step_hosted`)."""
    fw["f_cmd"][i] = 0.0


def power_on(fw: np.ndarray, ps: np.ndarray, pp: np.ndarray, i: int, t: float) -> None:
    """Power vehicle i on again where it lies: on the floor below where it was (if the power came
    back before it landed, it is put down there), level at its heading, at rest, and with fresh
    firmware whose power-on calibration starts now (calibration.accumulate times it from cal_t0).
    Its gyro bias is cleared until that calibration ends, as at the first power-on."""
    fresh, _ = firmware.new(1)
    fw[i] = fresh[0]
    fw["cal_t0"][i] = t
    r = ps[i]
    qw, qx, qy, qz = (float(q) for q in r["quat"])
    psi = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))  # eq (10)
    r["quat"] = (math.cos(0.5 * psi), 0.0, 0.0, math.sin(0.5 * psi))
    r["pos"][2] = 0.0
    r["vel"] = 0.0
    r["omega"] = 0.0
    r["f"] = 0.0
    r["on_floor"] = True
    pp["gyro_bias"][i] = 0.0


# --------------------------------------------------------------------------------- the process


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


TEL_COLS = 18


@jit
def pack_telemetry(fw, i, t, out) -> None:
    """The numbers of one vehicle's telemetry into out (TEL_COLS,): one call, no record access."""
    r = fw[i]
    out[0] = r.phase
    out[1] = r.reason
    out[2] = r.pos_hat[0]
    out[3] = r.pos_hat[1]
    out[4] = r.pos_hat[2]
    out[5] = r.v_hat[0]
    out[6] = r.v_hat[1]
    out[7] = r.v_hat[2]
    out[8] = r.phi_hat
    out[9] = r.theta_hat
    out[10] = r.psi_hat
    out[11] = t - r.t_cmd
    out[12] = t - r.t_update
    out[13] = 1.0 if r.cmd_mocap_ok else 0.0
    out[14] = r.rejected_cmd
    out[15] = r.rejected_update
    out[16] = r.stale_cmd
    out[17] = r.n_transitions + (0.5 if r.poweron_cal_done else 0.0)


@jit
def pack_truth(ps, out) -> None:
    """(x, y, z, qw, qx, qy, qz, vx, vy, vz) of every plant into out (K, 10), speeds clamped."""
    for i in range(ps.shape[0]):
        r = ps[i]
        for j in range(3):
            out[i, j] = r.pos[j]
            out[i, 7 + j] = min(max(r.vel[j], -msg.MAX_SPEED), msg.MAX_SPEED)
        for j in range(4):
            out[i, 3 + j] = r.quat[j]


def telemetry(
    h: Hosted, fw: np.ndarray, t: float, steps: int, late: int, buf: np.ndarray | None = None
) -> msg.Telemetry:
    buf = np.empty(TEL_COLS) if buf is None else buf
    pack_telemetry(fw, h.index, t, buf)
    (ph, rs, x, y, z, vx, vy, vz, phi, theta, psi, cmd_age, upd_age, ok, rc, ru, sc, nt) = (
        buf.tolist()
    )
    phase = int(ph)
    reason = REASONS[int(rs)]
    n = int(nt)
    if phase == IDLE and nt - n == 0.0:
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
        x=x,
        y=y,
        z=z,
        vx=vx,
        vy=vy,
        vz=vz,
        phi=phi,
        theta=theta,
        psi=psi,
        cmd_age=cmd_age,
        update_age=upd_age,
        mocap_ok=ok > 0.5,
        rejected_cmd=int(rc),
        rejected_update=int(ru),
        rejected_decode=h.rejected_decode,
        stale_cmd=int(sc),
        steps=steps,
        late_steps=late,
        cmd_latency_ms=h.cmd_latency_ms,
        cmd_accept_ms=h.cmd_accept_ms,
        transitions=h.transitions,
    )


def truth(h: Hosted, row: list, t: float) -> msg.Truth:
    x, y, z, qw, qx, qy, qz, vx, vy, vz = row
    return msg.Truth(
        seq=h.truth_seq, t=t, x=x, y=y, z=z, qw=qw, qx=qx, qy=qy, qz=qz, vx=vx, vy=vy, vz=vz
    )


def telemetry_schedule(k: int) -> list[list[int]]:
    """For each step of an 80-step cycle, the hosted vehicles whose telemetry is due: each vehicle
    exactly 3 times per 80 steps (30 Hz at 800 Hz), evenly spaced, the K vehicles staggered."""
    sched: list[list[int]] = [[] for _ in range(TEL_CYCLE)]
    for i in range(k):
        off = (i * TEL_CYCLE) // max(k, 1)
        for j in range(TEL_PER_CYCLE):
            sched[(off + (j * TEL_CYCLE) // TEL_PER_CYCLE) % TEL_CYCLE].append(i)
    return sched


def warm_up() -> None:
    """Compile (or load from cache) the kernel before the clock starts."""
    fw, fp, ps, pp = new_fleet(["v01"])
    upds = np.zeros((INBOX, UPD_COLS))
    step_hosted(fw, fp, ps, pp, np.ones(1, np.bool_), 0.0, upds, 0)
    accept_command(fw, fp, 0, 0, 0.0, 0.0, 0.0, 0.0, False, 0.0)
    pack_truth(ps, np.zeros((1, 10)))
    msg.encode(telemetry(Hosted("v01", 0), fw, 0.0, 0, 0))
    from channels.transport import LinkedPublisher, set_link

    class _Null:
        def put(self, payload):
            pass

    lp = LinkedPublisher(_Null())  # compile the link model before it is first needed
    set_link(lp.link, loss=0.5, delay=0.001)
    lp.put(b"x", 0.0)
    lp.pump(1.0)


def realtime(priority: int = RT_PRIORITY) -> str:
    """Give the calling thread SCHED_FIFO ``priority``, as flight firmware runs: a woken loop then
    preempts ordinary work instead of queueing behind it, which with tens of processes on 2 cores
    is what makes steps late (measured: 12 vehicles in 12 processes 3.2 % -> 0.15 % late).

    Threads started afterwards inherit it: :func:`run` calls it at half the priority before
    opening the Zenoh session (its I/O threads then deliver a command without waiting behind
    ordinary work: p99 latency 4.6 -> 3.4 ms at 12 processes), and at full priority for the loop
    after. The loop sleeps most of each period, and the kernel's RT throttling
    (sched_rt_runtime_us) caps any runaway. ``ARENA_RT_PRIORITY=0`` (or no CAP_SYS_NICE, as in an
    unprivileged container) leaves ordinary scheduling. Returns what it did, for the log."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return "normal scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (OSError, PermissionError):
        return "normal scheduling (no permission for SCHED_FIFO)"


class _Stop(Exception):
    pass


def run(
    ids: list[str],
    connect: list[str] | None,
    arena: str = "fma",
    duration: float = 0.0,
    listen: list[str] | None = None,
    log=sys.stderr,
    firmware_params: dict | None = None,
    errors: list[Errors] | None = None,
) -> int:
    """Run the hosted vehicles until SIGINT/SIGTERM (or ``duration`` s, if > 0).

    ``firmware_params`` overrides FIRMWARE_PARAMS fields (e.g. ``cmd_timeout``) for every vehicle.
    ``errors`` is each vehicle's plant error model and drawn errors (:func:`draw_fleet`, or a live
    campaign's per-trial draws); None flies the ideal plant.
    """
    import zenoh

    from arena.faults import FaultBoard
    from channels import transport as live
    from channels.transport import LinkedPublisher, LinkSet, reset_link, set_link

    warm_up()
    k = len(ids)
    errors = errors or [(IDEAL_VEHICLE, np.zeros(3), np.ones(4))] * k
    fw, fp, ps, pp = new_fleet(ids, firmware_params, errors)
    residual_bias = [np.asarray(b, dtype=float) for _, b, _ in errors]
    uncalibrated = list(range(k))  # vehicles whose gyro has not yet taken its residual bias
    alive = np.ones(k, dtype=np.bool_)
    hosted = [Hosted(vid, i) for i, vid in enumerate(ids)]

    realtime(RT_PRIORITY // 2)  # Zenoh's threads, started now, inherit this (below the loop's)
    session = live.open_session(connect=connect, listen=listen)
    cmd_subs, upd_subs, truth_pubs, tokens = [], [], [], []
    links = LinkSet()
    pending: list = []  # (hosted, sent_ns) of commands accepted since the last step began
    steps = 0  # steps done (the loop's counter; the command callback reads it for t)

    def on_command(h: Hosted):
        i = h.index

        def on_cmd(sample) -> None:
            # Zenoh's network thread, as the sample arrives (a radio-receive interrupt): validate
            # and latch now, holding the GIL, so never in the middle of a compiled step. t is the
            # step that will use it (the one running or next), as when drained at a step's start.
            try:
                c = msg.decode(sample.payload.to_bytes(), msg.Command)
            except msg.RejectedMessage:
                h.rejected_decode += 1
                return
            if not alive[i]:
                return  # powered off (kill fault): the radio is dead too
            if not fw["poweron_cal_done"][i]:
                h.held_cmds += 1  # calibrating on the floor: not yet
                return
            ok = accept_command(fw, fp, i, c.seq, c.c, c.p, c.q, c.r, c.mocap_ok, steps * DT)
            if ok and c.sent_ns > 0:
                h.cmd_accept_ms = (time.time_ns() - c.sent_ns) / 1e6
                pending.append((h, c.sent_ns))  # after the latch: see the step loop

        return on_cmd

    for vid, h in zip(ids, hosted, strict=True):
        cmd_subs.append(
            session.declare_subscriber(
                live.cmd_key(arena, vid), zenoh.handlers.Callback(on_command(h), indirect=False)
            )
        )
        upd_subs.append(
            session.declare_subscriber(live.update_key(arena, vid), zenoh.handlers.RingChannel(16))
        )
        truth_pubs.append(live.stream_publisher(session, live.truth_key(arena, vid)))
        links.add(
            vid,
            "telemetry",
            LinkedPublisher(
                live.stream_publisher(session, live.telemetry_key(arena, vid), express=False)
            ),
        )
        tokens.append(live.declare_alive(session, arena, vid))
    batch_pub = live.stream_publisher(session, live.truth_batch_key(arena, ids[0]))
    faults = FaultBoard(session, arena, serve=False)

    stop = SignalStop()

    upds = np.zeros((INBOX, UPD_COLS))
    truth_buf = np.zeros((k, 10))
    tel_buf = np.zeros(TEL_COLS)
    tel_sched = telemetry_schedule(k)
    tel_pubs = [links.get(vid, "telemetry") for vid in ids]
    legacy: list[int] = []  # hosted vehicles whose per-vehicle truth key has a subscriber
    batch_seq = 0
    TruthBatch, encode = msg.TruthBatch, msg.encode
    freeze_gc()  # arena.lifecycle: a full collection would outlast the command timeout
    sched = realtime()
    steps = late = resyncs = 0
    alive_all = True
    live_idx = list(range(k))  # the hosted vehicles still alive (alive[] as a Python list)
    t0 = time.monotonic()
    mono = time.monotonic
    sleep = time.sleep
    decode = msg.decode
    StateUpdate, Rejected = msg.StateUpdate, msg.RejectedMessage
    print(
        f"arena vehicle: {', '.join(ids)} on {connect or listen} (arena {arena}, {sched})",
        file=log,
        flush=True,
    )
    models = sorted({" ".join(as_items(v)) or "ideal" for v, _, _ in errors})
    print(f"arena vehicle: plant model: {' | '.join(models)}", file=log, flush=True)
    try:
        while not stop.flag:
            deadline = t0 + steps * DT
            now = mono()
            if now < deadline:
                sleep(deadline - now)
                now = mono()
            behind = now - deadline
            if behind > DT:
                late += 1
                if behind > RESYNC_BEHIND:  # suspended or starved: re-anchor, do not sprint
                    t0 = now - steps * DT
                    resyncs += 1
            t = steps * DT
            # ------------------------------------------------------------ inputs
            n_upd = 0
            for i in live_idx:
                h = hosted[i]
                sub = upd_subs[i]
                while n_upd < INBOX:
                    s = sub.try_recv()
                    if s is None:
                        break
                    try:
                        u = decode(s.payload.to_bytes(), StateUpdate)
                    except Rejected:
                        h.rejected_decode += 1
                        continue
                    row = upds[n_upd]
                    row[0] = i
                    row[1] = u.seq
                    row[2] = u.x
                    row[3] = u.y
                    row[4] = u.z
                    row[5] = u.vx
                    row[6] = u.vy
                    row[7] = u.vz
                    row[8] = u.phi
                    row[9] = u.theta
                    row[10] = u.psi
                    row[11] = 1.0 if u.stationary else 0.0
                    n_upd += 1
            # ------------------------------------------------------------ one step, all vehicles
            # commands latched before this swap are used by this step; one latched in between
            # (the callback appends after latching) counts for the next step: never early
            used, pending = pending, []
            step_hosted(fw, fp, ps, pp, alive, t, upds, n_upd)
            if used:
                now_ns = time.time_ns()
                for h, sent_ns in used:
                    h.cmd_latency_ms = (now_ns - sent_ns) / 1e6
            steps += 1
            # ------------------------------------------------------------ outputs
            # truth at 200 Hz: all hosted vehicles in one message, one put
            if steps % TRUTH_EVERY == 0:
                pack_truth(ps, truth_buf)
                batch_seq += 1
                if alive_all:
                    rows, bids = truth_buf.tolist(), ids
                else:
                    live_i = np.flatnonzero(alive)
                    rows, bids = truth_buf[live_i].tolist(), [ids[i] for i in live_i]
                t_state = steps * DT  # the rows are the state at the end of this step
                if bids:
                    batch_pub.put(encode(TruthBatch(seq=batch_seq, t=t_state, ids=bids, rows=rows)))
                for i in legacy:  # the per-vehicle keys, for whoever listens to them
                    if alive[i]:
                        h = hosted[i]
                        h.truth_seq += 1
                        truth_pubs[i].put(encode(truth(h, truth_buf[i].tolist(), t_state)))
            if uncalibrated and steps % TRUTH_EVERY == 0:
                # the power-on calibration is over: from now on the gyro reads its residual bias
                for i in [j for j in uncalibrated if fw["poweron_cal_done"][j]]:
                    pp["gyro_bias"][i] = residual_bias[i]
                    uncalibrated.remove(i)
            if steps % MATCH_EVERY == 1:
                legacy = [i for i in range(k) if alive[i] and live.matching(truth_pubs[i])]
            # telemetry: exactly 30 Hz per vehicle, the K messages spread over the steps
            for i in tel_sched[steps % TEL_CYCLE]:
                if alive[i]:
                    h = hosted[i]
                    h.tel_seq += 1
                    tel_pubs[i].put(encode(telemetry(h, fw, t, steps, late, tel_buf)), now)
            links.pump(now)
            if steps % FAULT_EVERY == 0 and faults.poll():
                for h in hosted:
                    st = faults.table.link_state(h.vid, "data")
                    pub = links.get(h.vid, "telemetry")
                    if pub is None:
                        continue
                    reset_link(pub.link)
                    set_link(pub.link, **st)
                    killed = faults.table.any("kill", h.vid)
                    if h.alive == killed:  # power cut, or the cut cleared / expired
                        i = h.index
                        h.alive = alive[i] = not killed
                        alive_all = bool(alive.all())
                        live_idx = [j for j in range(k) if alive[j]]
                        if killed:
                            power_off(fw, i)
                            tokens[i].undeclare()
                            if i in uncalibrated:
                                uncalibrated.remove(i)
                            print(f"arena vehicle: {h.vid} killed by fault", file=log, flush=True)
                            continue
                        while upd_subs[i].try_recv() is not None:  # queued while it was off
                            pass
                        power_on(fw, ps, pp, i, t)
                        uncalibrated.append(i)
                        h.held_cmds, h.n_transitions, h.transitions = 0, -1, []
                        h.cmd_latency_ms, h.cmd_accept_ms = math.nan, math.inf
                        tokens[i] = live.declare_alive(session, arena, h.vid)
                        x, y, _ = ps["pos"][i].tolist()
                        print(
                            f"arena vehicle: {h.vid} powered on again at ({x:+.2f}, {y:+.2f})",
                            file=log,
                            flush=True,
                        )
            if duration and t >= duration:
                break
    finally:
        stop.restore()
        undeclare_quietly(*(tok for i, tok in enumerate(tokens) if alive[i]))
        faults.close()
        session.close()
        n = max(steps, 1)
        print(
            f"arena vehicle: stopped after {steps} steps, {late} late ({100.0 * late / n:.2f} %),"
            f" {resyncs} resyncs",
            file=log,
            flush=True,
        )
    return 0


def main(argv=None) -> int:  # pragma: no cover - `python -m vehicle.process` for debugging
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--id", default="v01")
    ap.add_argument("--count", type=int, default=1)
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447")
    ap.add_argument("--arena", default="fma")
    a = ap.parse_args(argv)
    return run(hosted_ids(a.id, a.count), [a.connect], a.arena)


if __name__ == "__main__":  # pragma: no cover
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
