"""The motion-capture service (`arena mocap`): true poses in, measured poses out at 200 Hz.

It subscribes to the truth of every vehicle (simulation only: in the real arena the cameras see the
markers) as the vehicle processes' :class:`channels.messages.TruthBatch` messages (one per process
and tick), runs :func:`mocap.model.measure` for all of them in one compiled call on its own 200 Hz
clock and publishes one :class:`channels.messages.MocapBatch` per frame (one put for the fleet);
the per-vehicle :class:`channels.messages.MocapPose` keys are published as well, but only for those
some subscriber (the dashboard, a campaign recorder) is listening to. Faults come from
:mod:`arena.faults`: ``occlude <id>`` hides one vehicle, ``mocap-outage`` hides all,
``mocap-crash`` silences the whole service (as when the commercial mocap software crashed in
Orléans, Sec. VI).
"""

from __future__ import annotations

import gc
import math
import signal
import sys
import zlib

import numpy as np

from channels import messages as msg
from channels.pacing import Pacer
from mocap.model import MOCAP_PARAMS, MOCAP_STATE, measure
from vehicle.jit import jit
from vehicle.process import RT_PRIORITY, realtime
from vehicle.rng import seed_state

TRUTH_TIMEOUT = 0.1  # s without truth: the vehicle is gone, no frames for it


@jit
def measure_all(ms, mp, pos, quat, have, out, seen) -> None:
    """One frame for every known vehicle (seen[i] False if occluded, out, or without truth)."""
    for i in range(ms.shape[0]):
        seen[i] = False
        if have[i]:
            seen[i] = measure(ms[i], mp[i], pos[i], quat[i], out[i])


class Fleet:
    """Per-vehicle mocap records, grown as vehicles appear."""

    def __init__(self, capacity: int = 16):
        self.ids: list[str] = []
        self.index: dict[str, int] = {}
        self._alloc(capacity)

    def _alloc(self, cap: int) -> None:
        old = getattr(self, "ms", None)
        ms, mp = MOCAP_STATE.new(cap), MOCAP_PARAMS.new(cap)
        pos = np.zeros((cap, 3))
        quat = np.zeros((cap, 4))
        quat[:, 0] = 1.0
        t_truth = np.full(cap, -math.inf)
        if old is not None:
            n = len(old)
            ms[:n], mp[:n] = self.ms, self.mp
            pos[:n], quat[:n], t_truth[:n] = self.pos, self.quat, self.t_truth
        self.ms, self.mp, self.pos, self.quat, self.t_truth = ms, mp, pos, quat, t_truth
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
        return i


def vehicle_of(key: str) -> str:  # kept for callers of the per-vehicle truth keys
    """arena/<arena>/vehicle/<id>/truth -> id"""
    parts = key.split("/")
    try:
        return parts[parts.index("vehicle") + 1]
    except (ValueError, IndexError):
        return ""


def run(
    connect,
    arena: str = "fma",
    rate_hz: float = 200.0,
    duration: float = 0.0,
    listen=None,
    log=sys.stderr,
) -> int:
    import zenoh

    from arena.faults import FaultBoard
    from channels import transport as live

    fleet = Fleet()
    measure_all(fleet.ms, fleet.mp, fleet.pos, fleet.quat, fleet.have, fleet.out, fleet.seen)
    realtime(RT_PRIORITY // 2)  # as the vehicles (vehicle.process.realtime), Zenoh's threads too
    session = live.open_session(connect=connect, listen=listen)
    sub = session.declare_subscriber(
        live.truth_batch_key(arena, "*"), zenoh.handlers.FifoChannel(16384)
    )
    batch_pub = live.stream_publisher(session, live.pose_batch_key(arena))
    pubs: dict[str, object] = {}  # per-vehicle pose publishers
    listened: set[int] = set()  # vehicles whose per-vehicle pose key has a subscriber
    slots: dict[tuple, np.ndarray] = {}  # a batch's ids -> their fleet slots
    faults = FaultBoard(session, arena, serve=True)
    token = live.declare_alive(session, arena, "mocap", role="mocap")
    stop = {"flag": False}

    def _on_signal(signum, frame):
        stop["flag"] = True

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    # numba and zenoh leave ~10^5 long-lived objects: a full collection of them takes 20-50 ms,
    # longer than the vehicles' command timeout. Freeze them so the GC never walks them again.
    gc.collect()
    gc.freeze()
    pacer = Pacer(1.0 / rate_hz)
    t_start = pacer.t0
    rejected = frames = 0
    crashed = False
    print(
        f"arena mocap: {rate_hz:.0f} Hz on {connect or listen} (arena {arena})",
        file=log,
        flush=True,
    )
    try:
        while not stop["flag"]:
            now = pacer.tick()
            k = pacer.k
            # truth in (latest per vehicle): one batch per vehicle process
            while True:
                s = sub.try_recv()
                if s is None:
                    break
                try:
                    tb = msg.decode(s.payload.to_bytes(), msg.TruthBatch)
                except msg.RejectedMessage:
                    rejected += 1
                    continue
                ids = tuple(tb.ids)
                idx = slots.get(ids)
                if idx is None:
                    idx = slots[ids] = np.array([fleet.slot(v) for v in ids], dtype=np.intp)
                rows = np.array(tb.rows)
                fleet.pos[idx] = rows[:, 0:3]
                fleet.quat[idx] = rows[:, 3:7]
                fleet.t_truth[idx] = now
            if k % 10 == 0 and faults.poll() or k == 1:
                tab = faults.table
                crashed = tab.any("mocap-crash")
                fleet.ms["outage"] = tab.any("mocap-outage")
                for vid, i in fleet.index.items():
                    fleet.ms["visible"][i] = not tab.any("occlude", vid)
            if crashed:
                continue
            n = len(fleet.ids)
            if n == 0:
                continue
            fleet.have[:n] = (now - fleet.t_truth[:n]) <= TRUTH_TIMEOUT
            measure_all(
                fleet.ms, fleet.mp, fleet.pos, fleet.quat, fleet.have, fleet.out, fleet.seen
            )
            t_cap = now
            seen = np.flatnonzero(fleet.seen[:n])
            if seen.size:
                ids = fleet.ids
                batch_pub.put(
                    msg.encode(
                        msg.MocapBatch(
                            t=t_cap,
                            ids=[ids[i] for i in seen],
                            seqs=fleet.ms["seq"][seen].tolist(),
                            rows=fleet.out[seen].tolist(),
                        )
                    )
                )
                frames += int(seen.size)
            if k % 50 == 1:  # 4 Hz: who listens to the per-vehicle keys
                for vid in fleet.ids[len(pubs) :]:
                    pubs[vid] = live.stream_publisher(session, live.pose_key(arena, vid))
                listened = {i for i, vid in enumerate(fleet.ids) if live.matching(pubs[vid])}
            if listened:
                for i in seen:
                    if i not in listened:
                        continue
                    o = fleet.out[i].tolist()
                    pubs[fleet.ids[i]].put(
                        msg.encode(
                            msg.MocapPose(
                                seq=int(fleet.ms["seq"][i]),
                                t=t_cap,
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
        for s, h in old.items():
            signal.signal(s, h)
        try:
            token.undeclare()
        except Exception:
            pass
        faults.close()
        session.close()
        print(
            f"arena mocap: stopped, {frames} frames, {rejected} truths rejected",
            file=log,
            flush=True,
        )
    return 0
