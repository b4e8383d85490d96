"""The batched keys: one message per tick for all the vehicles of one vehicle process.

Commands and state updates from the ground station and telemetry to it travel as batches
(channels.keys.batch); each row keeps its own vehicle's link model, lease check and sequence
number, and the per-vehicle keys stay for any other client. Messages, the row-level link and the
ground station's source binding are tested without processes; one `arena vehicle` process
hosting three vehicles on a router of its own (marked ``live``) is commanded by the test.
"""

from __future__ import annotations

import math
import time

import msgspec
import pytest
import zenoh
from live_helpers import LiveArena

from arena.ground import Ground, MissionSpec
from channels import keys
from channels import messages as msg
from channels import session as zs
from channels.batch import BatchSender
from channels.link import new_link, set_link

ARENA = "batches"
IDS = ["v01", "v02", "v03"]


def _rows(n: int, c: float = 1.0) -> list[tuple]:
    return [(i + 1, c, 0.0, 0.0, 0.0, True) for i in range(n)]


# ------------------------------------------------------------------------------- no processes


def test_batches_round_trip_and_bad_ones_are_refused() -> None:
    cb = msg.CommandBatch(seq=1, ids=["v01", "v02"], rows=_rows(2), sent_ns=5, lease=7)
    back = msg.decode(msg.encode(cb), msg.CommandBatch)
    assert back == cb and back.rows[1][1] == 1.0 and back.lease == 7
    ub = msg.UpdateBatch(seq=1, ids=["v01"], rows=[(3, 0, 0, 1, 0, 0, 0, 0, 0, 0, False)])
    assert msg.decode(msg.encode(ub), msg.UpdateBatch).rows[0][3] == 1.0  # z
    zero = dict.fromkeys(("t", "x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi"), 0.0)
    tel = msg.Telemetry(
        seq=1, id="v01", phase="idle", reason="none", cmd_age=math.inf, update_age=math.inf,
        mocap_ok=False, rejected_cmd=0, rejected_update=0, rejected_decode=0, stale_cmd=0,
        steps=0, late_steps=0, **zero,
    )  # fmt: skip
    tb = msg.TelemetryBatch(seq=1, rows=[tel])
    assert msg.encode(msg.decode(msg.encode(tb), msg.TelemetryBatch)) == msg.encode(tb)
    bad = [
        msg.CommandBatch(seq=1, ids=["v01", "v02"], rows=_rows(1)),  # one row short
        msg.CommandBatch(seq=1, ids=["v01"], rows=[(1, math.nan, 0.0, 0.0, 0.0, True)]),
        msg.CommandBatch(seq=1, ids=["v01"], rows=[(1, 1e3, 0.0, 0.0, 0.0, True)]),  # thrust
        msg.CommandBatch(seq=1, ids=["v0/1"], rows=_rows(1)),  # not an id
        msg.TelemetryBatch(seq=1, rows=[msgspec.structs.replace(tel, z=math.nan)]),
    ]
    for b in bad:
        with pytest.raises(msg.RejectedMessage):
            msg.decode(msgspec.msgpack.encode(b), type(b))


class _Pub:
    def __init__(self):
        self.sent: list[msg.CommandBatch] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(msg.decode(payload, msg.CommandBatch))


def _sender() -> tuple[BatchSender, _Pub]:
    pub = _Pub()

    def build(ids: list[str], rows: list, made_ns: int) -> bytes:
        return msg.encode(msg.CommandBatch(1, ids, rows, sent_ns=made_ns))

    return BatchSender(pub, build), pub


def test_each_row_crosses_its_own_vehicles_link() -> None:
    """One put per flush with every vehicle's row; a cut link drops that vehicle's rows only
    (counted on its link); a delayed row goes out with the first flush after its arrival time,
    and one cut while in flight is dropped."""
    s, pub = _sender()
    links = {v: new_link() for v in IDS}
    set_link(links["v02"], down=True)
    for v in IDS:
        s.add(v, (1, 1.0, 0.0, 0.0, 0.0, True), links[v], now=0.0)
    assert s.flush(0.0) == 2 and len(pub.sent) == 1 and pub.sent[0].ids == ["v01", "v03"]
    assert int(links["v02"]["dropped"][0]) == 1 and int(links["v01"]["sent"][0]) == 1
    set_link(links["v02"], down=False)
    set_link(links["v03"], delay=0.05)
    for v in IDS:
        s.add(v, (2, 1.0, 0.0, 0.0, 0.0, True), links[v], now=1.0)
    assert s.flush(1.0) == 2 and pub.sent[-1].ids == ["v01", "v02"]
    assert s.in_flight == 1 and s.flush(1.02) == 0 and len(pub.sent) == 2  # not due: no put
    assert s.flush(1.06) == 1 and pub.sent[-1].ids == ["v03"] and pub.sent[-1].rows[0][0] == 2
    assert pub.sent[-1].sent_ns < pub.sent[-2].sent_ns  # made before the rows sent at 1.0
    s.add("v03", (3, 1.0, 0.0, 0.0, 0.0, True), links["v03"], now=2.0)
    set_link(links["v03"], down=True)  # cut while the row is in flight
    assert s.flush(2.1) == 0 and int(links["v03"]["dropped"][0]) >= 1


def _heard(g: Ground, vid: str, t: float, source: str):
    return g.heard(vid, "idle", "none", t, owner=g.owner, source=source)


def test_a_vehicle_is_bound_to_the_first_process_that_speaks_for_it() -> None:
    """Rows about v01 from another vehicle process are refused and counted, until v01's token
    goes and comes back (a restarted process may host it under another source)."""
    g = Ground(MissionSpec(), capacity=8)
    tr = g.add("v01", 1.0)
    assert _heard(g, "v01", 1.0, "v01") is tr and tr.source == "v01"
    assert _heard(g, "v01", 1.1, "v05") is None and g.foreign_rows == 1
    assert float(g.gs["t_heard"][tr.index]) == 1.0  # nothing applied
    g.remove("v01", 2.0)
    g.add("v01", 2.5)
    assert _heard(g, "v01", 2.6, "v05") is tr and tr.source == "v05"


def test_one_process_is_commanded_in_one_tick_others_on_their_own_slots() -> None:
    """The vehicles of one process get their 60 Hz commands (and 10 Hz update slots) in the
    same tick, so each pass sends one batch per process; two processes are on different ticks."""
    g = Ground(MissionSpec(), capacity=16)
    t0 = 10.0
    sources = {f"v{i + 1:02d}": "v01" if i < 4 else "v05" for i in range(8)}
    for vid, src in sources.items():
        tr = g.add(vid, t0)
        _heard(g, vid, t0, src)
        g.take_off(tr, t0)
    ticks: dict[str, set[int]] = {v: set() for v in sources}
    for k in range(500):  # 1 s of 2 ms ticks
        for tr, _ in g.step_commands(t0 + 0.002 * k):
            ticks[tr.vid].add(k)
    assert all(59 <= len(ks) <= 61 for ks in ticks.values()), ticks
    assert all(ticks[v] == ticks["v01"] for v in ("v02", "v03", "v04"))  # one batch a pass
    assert all(ticks[v] == ticks["v05"] for v in ("v06", "v07", "v08"))
    assert not ticks["v01"] & ticks["v05"]  # the two processes never share a tick
    up = g.ob["t_next_update"]
    assert len({round(float(up[i]), 9) for i in range(4)}) == 1
    assert len({round(float(up[i]), 9) for i in range(4, 8)}) == 1
    assert float(up[0]) != float(up[4])


# ------------------------------------------------------------------------ a vehicle process


@pytest.fixture
def host(tmp_path):
    """One `arena vehicle` process hosting v01..v03 (its own user), calibrated, no owner."""
    a = LiveArena(tmp_path, arena=ARENA, hosts=[IDS])
    try:
        a.start_router()
        a.start("v01", "vehicle", "--id", "v01", "--count", "3")
        a.observe(truth=False)  # on the per-vehicle keys: published because someone listens
        a.wait(
            lambda: all(v in a.tel and a.tel[v].reason != "calibrating" for v in IDS),
            30.0,
            "three calibrated",
        )
        yield a
    finally:
        a.close()


def _lease_all(a: LiveArena) -> int:
    """Become the owner of all three under one token, as a ground station does."""
    s = a.writer(keys.lease(ARENA, "v01"))
    a.sessions["alive-test"] = s.liveliness().declare_token(keys.alive(ARENA, "offboard", "test"))
    token = 123456789
    req = msg.encode(msg.Lease(owner="test", token=token))

    def granted() -> bool:
        for v in IDS:
            s.put(keys.lease(ARENA, v), req)
        return all(a.tel[v].owner == "test" for v in IDS)

    a.wait(granted, 10.0, "the three leases", poll=0.1)
    return token


@pytest.mark.live
def test_a_vehicle_process_takes_its_vehicles_rows_of_a_batch_under_their_owners_lease(host):
    """A command batch for the process's source: each hosted vehicle accepts its own row (its
    latencies reported), a row for a vehicle it does not host is ignored, a batch under another
    lease is refused and counted per vehicle, garbage is counted; an update batch reaches all
    three; their telemetry comes as one batch of three rows at 30 Hz and, while this test
    listens there, on each vehicle's own key too."""
    a = host
    lease = _lease_all(a)
    s = a.writer(keys.batch(ARENA, "v01", "cmd"))
    cmd_pub = zs.command_publisher(s, keys.batch(ARENA, "v01", "cmd"))
    upd_pub = zs.data_publisher(s, keys.batch(ARENA, "v01", "update"))
    assert zs.wait_matching(cmd_pub, 10.0) and zs.wait_matching(upd_pub, 10.0)
    ids = [*IDS, "v09"]
    rows = [(1, 0.0, 0.0, 0.0, 0.0, True) for _ in ids]
    cmd_pub.put(msg.encode(msg.CommandBatch(1, ids, rows, sent_ns=time.time_ns(), lease=lease)))
    a.wait(lambda: all(math.isfinite(a.tel[v].cmd_latency_ms) for v in IDS), 10.0, "three accepted")
    assert all(a.tel[v].foreign == 0 and a.tel[v].stale_cmd == 0 for v in IDS)
    rows2 = [(2, 13.0, 0.0, 0.0, 0.0, True) for _ in ids]
    cmd_pub.put(msg.encode(msg.CommandBatch(2, ids, rows2, lease=lease + 1)))  # not the owner
    a.wait(lambda: all(a.tel[v].foreign == 1 for v in IDS), 10.0, "three refused")
    cmd_pub.put(b"\xc1")
    a.wait(lambda: a.tel["v01"].rejected_decode == 1, 10.0, "the garbage counted")
    upd = [(1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, True) for _ in IDS]
    upd_pub.put(msg.encode(msg.UpdateBatch(1, IDS, upd, lease=lease)))
    a.wait(lambda: all(math.isfinite(a.tel[v].update_age) for v in IDS), 10.0, "updates in")

    sub = a.session.declare_subscriber(
        keys.batch(ARENA, "v01", "telemetry"), zenoh.handlers.FifoChannel(1000)
    )
    got: list[msg.TelemetryBatch] = []
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        if (x := sub.try_recv()) is not None:
            got.append(msg.decode(x.payload.to_bytes(), msg.TelemetryBatch))
        else:
            time.sleep(0.002)
    sub.undeclare()
    assert 50 <= len(got) <= 70, len(got)  # 30 Hz
    assert all([t.id for t in b.rows] == IDS for b in got)
    assert [b.seq for b in got] == list(range(got[0].seq, got[0].seq + len(got)))
    n0 = len(a.tel_history["v02"])
    a.wait(lambda: len(a.tel_history["v02"]) >= n0 + 10, 5.0, "v02's telemetry on its own key")
    assert a.alive("v01"), a.log("v01")
