"""The motion-capture service (`arena mocap`): true poses in, measured poses out at 200 Hz.

It subscribes to the truth of every vehicle (simulation only: in the real arena the cameras see the
markers) as the vehicle processes' :class:`channels.messages.TruthBatch` messages (one per process
and tick), runs :func:`mocap.model.measure` for all of them in one compiled call on its own 200 Hz
clock and publishes one :class:`channels.messages.MocapBatch` per frame (one put for the fleet);
the per-vehicle :class:`channels.messages.MocapPose` keys are published as well, but only for those
some subscriber (the dashboard, a campaign recorder) is listening to. Faults come from
:mod:`channels.faults`: ``occlusion <id>`` hides one vehicle, ``mocap_outage`` hides all,
``mocap_crash`` silences the whole service (as when the commercial mocap software crashed in
Orléans, Sec. VI).

Timing:

* **Faults act at the next frame.** The fault board is polled every frame (about 1 us when nothing
  changed, measured), so an event that has reached the service before frame k is honoured in
  frame k, and a fault's expiry too; a vehicle seen for the first time starts under the faults in
  force.
* **A pose is stamped with the time its truth was valid**, not with the frame's loop time. Each
  vehicle process stamps its TruthBatch on its own clock; the service maps that clock onto its own
  monotonic one with :class:`ClockMap` (the least arrival-minus-truth-time seen lately, the arrival
  taken in the subscriber's callback, not when the frame loop gets round to it). The stamp is then
  late by the truth's quickest delivery (the least of many, a fraction of a millisecond on one
  host) and steady; the frame loop's own time would be 0-8 ms late and jitter with the phase
  between the two 200 Hz clocks. A truth measured in two frames (its next one not yet arrived)
  carries the same stamp in both, so the ground station's estimator sees the true time between
  two poses.
"""

from __future__ import annotations

import collections
import math
import sys
import time
import zlib

import numpy as np

from channels import fault_board, keys
from channels import messages as msg
from channels import session as zs
from channels.runtime import Pacer, SignalStop, freeze_gc, realtime, rt_priority, undeclare_quietly
from mocap.model import MOCAP_PARAMS, MOCAP_STATE, measure, set_noise
from vehicle.jit import jit
from vehicle.rng import seed_state

TRUTH_TIMEOUT = 0.1  # s without truth: the vehicle is gone, no frames for it
CLOCK_WINDOW = 1.0  # s: a ClockMap keeps the least delay of the last 1-2 windows


class ClockMap:
    """Maps one vehicle process's clock onto this service's monotonic clock.

    Every truth gives ``arrival - t``: the clock offset plus that message's delivery delay (>= 0).
    The least of them over the last one to two :data:`CLOCK_WINDOW` s is the offset plus the
    quickest delivery, so a stamp ``t + offset`` is never later than the truth's arrival, and
    later than the time ``t`` stands for by just that quickest delivery. Windowed rather than
    all-time, so the map follows a vehicle process that re-anchors its schedule after a stall (its
    world paused: its clock falls behind ours) and a drifting clock on another host, within 1-2 s.
    """

    __slots__ = ("offset", "_cur", "_prev", "_t_rotate", "_t_last")

    def __init__(self) -> None:
        self.offset = math.inf
        self._cur = self._prev = math.inf
        self._t_rotate = -math.inf
        self._t_last = -math.inf

    def update(self, arrival: float, t: float) -> float:
        """Fold in one truth (``t`` on its clock, arrived at ``arrival`` on ours); the offset.

        A clock that goes backwards is a new one (the vehicle process was restarted under the same
        ids): the map starts afresh rather than stamp its poses seconds in the past.
        """
        if t < self._t_last:
            self._cur = self._prev = math.inf
            self._t_rotate = -math.inf
        self._t_last = t
        if arrival >= self._t_rotate:
            self._prev, self._cur = self._cur, math.inf
            self._t_rotate = arrival + CLOCK_WINDOW
        d = arrival - t
        if d < self._cur:
            self._cur = d
        self.offset = min(self._cur, self._prev)
        return self.offset


@jit
def measure_all(ms, mp, pos, quat, have, out, seen) -> None:
    """One frame for every known vehicle (seen[i] False if occluded, out, or without truth)."""
    for i in range(ms.shape[0]):
        seen[i] = False
        if have[i]:
            seen[i] = measure(ms[i], mp[i], pos[i], quat[i], out[i])


class Subjects:
    """The tracked subjects: per-vehicle mocap records, grown as vehicles appear (``ids`` in
    order of appearance)."""

    def __init__(self, capacity: int = 16, model=None):
        self.ids: list[str] = []
        self.index: dict[str, int] = {}
        self.model = model  # a vehicle.config.Vehicle: its mocap noise; None = MOCAP_PARAMS'
        self._alloc(capacity)

    def _alloc(self, cap: int) -> None:
        old = getattr(self, "ms", None)
        ms, mp = MOCAP_STATE.new(cap), MOCAP_PARAMS.new(cap)
        pos = np.zeros((cap, 3))
        quat = np.zeros((cap, 4))
        quat[:, 0] = 1.0
        t_rx = np.full(cap, -math.inf)
        t_cap = np.full(cap, -math.inf)
        if old is not None:
            n = len(old)
            ms[:n], mp[:n] = self.ms, self.mp
            pos[:n], quat[:n] = self.pos, self.quat
            t_rx[:n], t_cap[:n] = self.t_rx, self.t_cap
        self.ms, self.mp, self.pos, self.quat = ms, mp, pos, quat
        self.t_rx = t_rx  # arrival of the latest truth, our clock: is the vehicle still there?
        self.t_cap = t_cap  # when that truth was valid, our clock: the pose's stamp
        self.out = np.zeros((cap, 7))
        self.seen = np.zeros(cap, dtype=np.bool_)
        self.have = np.zeros(cap, dtype=np.bool_)

    def slot(self, vid: str) -> int:
        i = self.index.get(vid)
        if i is None:
            i = len(self.ids)
            if i >= len(self.ms):
                self._alloc(2 * len(self.ms))
            self.ids.append(vid)
            self.index[vid] = i
            self.ms["rng"][i] = seed_state(zlib.crc32(vid.encode()) & 0x7FFFFFFF, 2)
            if self.model is not None:
                set_noise(self.mp[i], self.model)
        return i


def claimed(combo: tuple, claims: dict, fleet: Subjects, t_rx: float) -> tuple[str, str] | None:
    """(vehicle id, source) when another source published one of ``combo``'s vehicles within
    TRUTH_TIMEOUT: one vehicle's truth from two processes (a clone) is refused."""
    for vid in combo[1]:
        old = claims.get(vid)
        i = fleet.index.get(vid)
        if old is not None and old[0] != combo[0] and t_rx - fleet.t_rx[i] <= TRUTH_TIMEOUT:
            return vid, old[0]
    return None


def run(
    connect,
    arena: str = "fma",
    rate_hz: float = 200.0,
    duration: float = 0.0,
    listen=None,
    log=sys.stderr,
    model=None,
    credential=None,
) -> int:
    """Serve poses until stopped. ``model`` (a vehicle.config.Vehicle, `arena mocap
    --model`) sets the measurement noise, as the simulator takes it from a campaign's [vehicle];
    None keeps MOCAP_PARAMS' 0.1 mm / 0.1 deg (Sec. II-C)."""
    fleet = Subjects(model=model)
    measure_all(fleet.ms, fleet.mp, fleet.pos, fleet.quat, fleet.have, fleet.out, fleet.seen)
    realtime(rt_priority() // 2)  # as the vehicles' Zenoh threads
    session = zs.open_session(connect=connect, listen=listen, credential=credential)
    # Truth arrives through a callback on Zenoh's network thread, which notes the arrival time
    # (for ClockMap) and queues the bytes for the frame loop: a channel handler would give only
    # the time the loop drains it, up to a whole frame later and phase-locked to the loop.
    inbox: collections.deque = collections.deque(maxlen=16384)
    mono = time.monotonic

    def _on_truth(sample) -> None:
        inbox.append((mono(), sample.key_expr, sample.payload.to_bytes()))

    sub = zs.callback_subscriber(session, keys.batch(arena, "*", "truth"), _on_truth)
    batch_pub = zs.stream_publisher(session, keys.batch(arena, keys.MOCAP_SOURCE, "mocap"))
    pubs: dict[str, object] = {}  # per-vehicle pose publishers
    listened: set[int] = set()  # vehicles whose per-vehicle pose key has a subscriber
    slots: dict[tuple, np.ndarray] = {}  # (source, ids) of a batch -> their fleet slots
    clocks: dict[tuple, ClockMap] = {}  # (source, ids) -> its publisher's clock
    claims: dict[str, tuple] = {}  # a vehicle id -> the (source, ids) that publishes its truth
    refused: set[tuple] = set()  # sources refused (another publishes their ids), reported once
    if zs.alive_keys(session, keys.alive(arena, "mocap", "*"), 2.0):
        sub.undeclare()
        session.close()
        print(f"arena mocap: error: a mocap service is already alive in arena {arena}", file=log)
        return 2
    faults = fault_board.FaultBoard(session, arena, serve=True, name="mocap")
    token = zs.declare_alive(session, keys.alive(arena, "mocap", "mocap"))

    def apply_faults() -> bool:
        """Fault table -> mocap state of every known vehicle; True while crashed."""
        tab = faults.table
        fleet.ms["outage"] = tab.any("mocap_outage")
        for vid, i in fleet.index.items():
            fleet.ms["visible"][i] = not tab.any("occlusion", vid)
        return tab.any("mocap_crash")

    stop = SignalStop()
    freeze_gc()
    pacer = Pacer(1.0 / rate_hz)
    t_start = pacer.t0
    rejected = frames = duplicates = 0
    crashed = apply_faults()
    popleft = inbox.popleft
    print(
        f"arena mocap: {rate_hz:.0f} Hz on {connect or listen} (arena {arena})",
        file=log,
        flush=True,
    )
    try:
        while not stop.flag:
            now = pacer.tick()
            k = pacer.k
            # truth in (latest per vehicle): one batch per vehicle process
            grew = False
            while inbox:
                t_rx, key, payload = popleft()
                try:
                    tb = msg.decode(payload, msg.TruthBatch)
                except msg.RejectedMessage:
                    rejected += 1
                    continue
                combo = (str(key), tuple(tb.ids))
                idx = slots.get(combo)
                if idx is None:
                    other = claimed(combo, claims, fleet, t_rx)
                    if other:
                        duplicates += 1
                        if combo not in refused:
                            refused.add(combo)
                            print(
                                f"arena mocap: refusing the truth of {other[0]} from "
                                f"{combo[0]}: {other[1]} publishes it",
                                file=log,
                                flush=True,
                            )
                        continue
                    n0 = len(fleet.ids)
                    idx = slots[combo] = np.array([fleet.slot(v) for v in combo[1]], np.intp)
                    clocks[combo] = ClockMap()
                    for vid in combo[1]:  # a source that published these ids before re-checks
                        old = claims.get(vid)
                        if old is not None and old != combo:
                            slots.pop(old, None)
                        claims[vid] = combo
                    refused.discard(combo)
                    grew |= len(fleet.ids) > n0
                rows = np.array(tb.rows)
                fleet.pos[idx] = rows[:, 0:3]
                fleet.quat[idx] = rows[:, 3:7]
                fleet.t_rx[idx] = t_rx
                fleet.t_cap[idx] = tb.t + clocks[combo].update(t_rx, tb.t)
            # faults: every frame (a poll costs ~1 us), so a change acts at the next frame
            if faults.poll() or grew:
                crashed = apply_faults()
            if crashed:
                continue
            n = len(fleet.ids)
            if n == 0:
                continue
            fleet.have[:n] = (now - fleet.t_rx[:n]) <= TRUTH_TIMEOUT
            measure_all(
                fleet.ms, fleet.mp, fleet.pos, fleet.quat, fleet.have, fleet.out, fleet.seen
            )
            seen = np.flatnonzero(fleet.seen[:n])
            if seen.size:
                ids = fleet.ids
                batch_pub.put(
                    msg.encode(
                        msg.MocapBatch(
                            t=now,
                            ids=[ids[i] for i in seen],
                            seqs=fleet.ms["seq"][seen].tolist(),
                            rows=fleet.out[seen].tolist(),
                            ts=fleet.t_cap[seen].tolist(),
                        )
                    )
                )
                frames += int(seen.size)
            if k % 50 == 1:  # 4 Hz: who listens to the per-vehicle keys
                for vid in fleet.ids[len(pubs) :]:
                    pubs[vid] = zs.stream_publisher(session, keys.mocap(arena, vid))
                listened = {i for i, vid in enumerate(fleet.ids) if zs.matching(pubs[vid])}
            if listened:
                for i in seen:
                    if i not in listened:
                        continue
                    o = fleet.out[i].tolist()
                    pubs[fleet.ids[i]].put(
                        msg.encode(
                            msg.MocapPose(
                                seq=int(fleet.ms["seq"][i]),
                                t=float(fleet.t_cap[i]),
                                x=o[0],
                                y=o[1],
                                z=o[2],
                                qw=o[3],
                                qx=o[4],
                                qy=o[5],
                                qz=o[6],
                            )
                        )
                    )
            if duration and now - t_start >= duration:
                break
    finally:
        stop.restore()
        undeclare_quietly(sub, token)
        faults.close()
        session.close()
        print(
            f"arena mocap: stopped, {frames} frames, {rejected} truths rejected, "
            f"{duplicates} from a second source",
            file=log,
            flush=True,
        )
    return 0
