"""The motion-capture service (`arena mocap`): true poses in, measured poses out at 200 Hz.

It subscribes to the truth of every vehicle (simulation only: in the real arena the cameras see the
markers), runs :func:`mocap.model.measure` for each one on its own 200 Hz clock and publishes one
:class:`channels.messages.MocapPose` per visible vehicle. Faults come from :mod:`arena.faults`:
``occlude <id>`` hides one vehicle, ``mocap-outage`` hides all, ``mocap-crash`` silences the whole
service (as when the commercial mocap software crashed in Orléans, Sec. VI).
"""

from __future__ import annotations

import gc
import math
import signal
import sys
import time
import zlib

import numpy as np

from channels import messages as msg
from mocap.model import MOCAP_PARAMS, MOCAP_STATE, measure
from vehicle.jit import jit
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


def vehicle_of(key: str) -> str:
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
    session = live.open_session(connect=connect, listen=listen)
    sub = session.declare_subscriber(live.truth_key(arena, "*"), zenoh.handlers.FifoChannel(16384))
    pubs: dict[str, object] = {}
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
    period = 1.0 / rate_hz
    t0 = time.monotonic()
    k = 0
    rejected = frames = 0
    crashed = False
    print(
        f"arena mocap: {rate_hz:.0f} Hz on {connect or listen} (arena {arena})",
        file=log,
        flush=True,
    )
    try:
        while not stop["flag"]:
            deadline = t0 + k * period
            now = time.monotonic()
            if now < deadline:
                time.sleep(deadline - now)
                now = time.monotonic()
            elif now - deadline > 0.25:
                t0 = now - k * period
            k += 1
            # truth in (latest per vehicle)
            while True:
                s = sub.try_recv()
                if s is None:
                    break
                key = str(s.key_expr)
                try:
                    tr = msg.decode(s.payload.to_bytes(), msg.Truth)
                except msg.RejectedMessage:
                    rejected += 1
                    continue
                i = fleet.slot(vehicle_of(key))
                fleet.pos[i] = (tr.x, tr.y, tr.z)
                fleet.quat[i] = (tr.qw, tr.qx, tr.qy, tr.qz)
                fleet.t_truth[i] = now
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
            for i in np.flatnonzero(fleet.seen[:n]):
                vid = fleet.ids[i]
                o = fleet.out[i]
                pub = pubs.get(vid)
                if pub is None:
                    pub = pubs[vid] = live.stream_publisher(session, live.pose_key(arena, vid))
                pub.put(
                    msg.encode(
                        msg.MocapPose(
                            seq=int(fleet.ms["seq"][i]),
                            t=t_cap,
                            x=float(o[0]),
                            y=float(o[1]),
                            z=float(o[2]),
                            qw=float(o[3]),
                            qx=float(o[4]),
                            qy=float(o[5]),
                            qz=float(o[6]),
                        )
                    )
                )
                frames += 1
            if duration and now - t0 >= duration:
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
