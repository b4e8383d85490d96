"""Timing of the live mocap service (`arena mocap`): when a fault takes effect and what a pose's
stamp means.

A real router and a real mocap process on a loopback port of their own; the test itself plays the
vehicle process, publishing TruthBatch messages it controls, so each frame can be traced back to
the truth it measured (by the truth's position) and nothing depends on how fast this host is.
Those tests are marked ``live``; the clock map and the batch schema, without processes, are fast.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh
from live_helpers import LiveArena

from channels import fault_board, faults, keys
from channels import messages as msg

ARENA = "campaign-timing"  # one session may then both publish truth and inject faults
IDS = ["v01", "v02"]
WITNESS_DX = 0.25  # v02 flies this far from v01 in x: tells the two rows apart


@pytest.fixture
def mocap(tmp_path) -> Iterator[tuple[LiveArena, zenoh.Session]]:
    """A router, a mocap process and a client session for the test, all gone at the end."""
    a = LiveArena(tmp_path, arena=ARENA)
    session = None
    try:
        a.start_router()
        a.start("mocap", "mocap")
        session = a.session_as("campaign")
        yield a, session
    finally:
        if session is not None:
            session.close()
        a.close()


def _truth_publisher(session: zenoh.Session):
    """The fake vehicle's publisher, with the QoS of arena.faults.publish (reliable, blocking,
    INTERACTIVE_HIGH): Zenoh keeps one session's messages of one priority in order, router
    included, so a truth put after a fault event reaches the mocap service after it."""
    return session.declare_publisher(
        keys.batch(ARENA, IDS[0], "truth"),
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.INTERACTIVE_HIGH,
        reliability=zenoh.Reliability.RELIABLE,
    )


def _batch(seq: int, t: float, x: float) -> bytes:
    rows = [
        (x + WITNESS_DX * i, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for i in range(len(IDS))
    ]
    return msg.encode(msg.TruthBatch(seq=seq, t=t, ids=IDS, rows=rows))


class FakeVehicle:
    """Publishes the truth of IDS every ``period`` s from a thread, v01 at x = ``marker``; alive
    as those vehicles (their liveliness tokens), so faults may target them."""

    def __init__(self, session: zenoh.Session, period: float, clock_offset: float = 0.0):
        self.pub = _truth_publisher(session)
        self.tokens = [
            session.liveliness().declare_token(keys.alive(ARENA, "vehicle", v)) for v in IDS
        ]
        self.period = period
        self.clock_offset = clock_offset  # its clock = our monotonic clock + this
        self.marker = 0.0
        self.sent: list[tuple[float, float, float]] = []  # (t own clock, t ours, x)
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def publish(self) -> None:
        with self.lock:
            now = time.monotonic()
            t = now + self.clock_offset
            self.pub.put(_batch(len(self.sent) + 1, t, self.marker))
            self.sent.append((t, now, self.marker))

    def _run(self) -> None:
        while not self.stop.wait(self.period):
            self.publish()

    def __enter__(self) -> FakeVehicle:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(5)
        self.pub.undeclare()
        for tok in self.tokens:
            tok.undeclare()


def _frames(session: zenoh.Session):
    return session.declare_subscriber(
        keys.batch(ARENA, keys.MOCAP_SOURCE, "mocap"), zenoh.handlers.FifoChannel(100_000)
    )


def _next_frame(sub, timeout: float = 10.0) -> tuple[float, msg.MocapBatch]:
    """The next MocapBatch and the (monotonic) time we received it."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        s = sub.try_recv()
        if s is not None:
            return time.monotonic(), msg.decode(s.payload.to_bytes(), msg.MocapBatch)
        time.sleep(0.0005)  # the polling interval: a frame's receipt time is known to ~0.5 ms
    raise AssertionError(f"no mocap frame within {timeout} s")


def _rows(frame: msg.MocapBatch) -> dict[str, float]:
    """id -> measured x of every vehicle in a frame."""
    return {vid: row[0] for vid, row in zip(frame.ids, frame.rows, strict=True)}


def _marker_of(frame: msg.MocapBatch) -> float | None:
    """The marker the witness v02 shows in this frame (which truth it measured)."""
    x = _rows(frame).get("v02")
    return None if x is None else round(x - WITNESS_DX)


def _wait_marker(sub, marker: float, what: str) -> tuple[msg.MocapBatch, int]:
    """Frames until the first one measuring the truth with ``marker``; (it, frames before it)."""
    skipped = 0
    for _ in range(2000):
        _, f = _next_frame(sub)
        if _marker_of(f) == marker:
            return f, skipped
        skipped += 1
    raise AssertionError(f"the mocap service never measured the truth after {what}")


@pytest.mark.live
def test_occlusion_takes_effect_at_the_next_frame(mocap) -> None:
    """A fault event that reached the service before a frame is honoured in that frame.

    The truth put right after the event reaches the service after it (same session, same
    priority), so the first frame that measures that truth was made after the event arrived: it
    must leave the occluded vehicle out, and the first frame measuring the truth put after the
    clear must show it again. Five rounds; with faults polled every 10th frame, each round would
    miss with probability 9/10.
    """
    a, session = mocap
    sub = _frames(session)
    with FakeVehicle(session, period=0.005) as veh:
        veh.publish()
        _wait_marker(sub, 0.0, "start-up")
        for rnd in range(1, 6):
            occlude = faults.make_fault("occlusion", "v01", source="test")
            fault_board.publish(session, ARENA, occlude)
            veh.marker = 10.0 * rnd
            veh.publish()
            first, _ = _wait_marker(sub, veh.marker, f"occlude round {rnd}")
            assert "v01" not in first.ids, (rnd, "the frame after the occlusion still shows v01")
            for _ in range(5):  # and it stays out
                _, f = _next_frame(sub)
                assert "v01" not in f.ids, rnd
                assert "v02" in f.ids, rnd

            fault_board.publish(
                session, ARENA, faults.make_clear("occlusion", "v01", source="test")
            )
            veh.marker = 10.0 * rnd + 5.0
            veh.publish()
            first, _ = _wait_marker(sub, veh.marker, f"clear round {rnd}")
            assert "v01" in first.ids, (rnd, "the frame after the clear still hides v01")
            assert _rows(first)["v01"] == pytest.approx(veh.marker, abs=0.01)
    assert a.alive("mocap"), a.log("mocap")


@pytest.mark.live
def test_pose_stamps_are_the_times_their_truths_were_valid(mocap) -> None:
    """Each pose carries the time its truth was valid (on the service's clock), not the frame's.

    The fake vehicle's clock runs 1000 s behind ours (another process's origin) and publishes
    every 12 ms, so most truths are measured by two or three 5 ms frames. Every frame of one truth
    must carry the same stamp (a frame-time stamp would advance 5 ms per frame), in ``ts`` of the
    batch and in ``t`` of the per-vehicle pose; and that stamp, on our clock, lies between the
    truth's publication and our receipt of its first frame (the service shares this host's
    monotonic clock), which brackets it without any timing threshold.
    """
    a, session = mocap
    sub = _frames(session)
    poses = session.declare_subscriber(
        keys.mocap(ARENA, "v01"), zenoh.handlers.FifoChannel(100_000)
    )
    pub = _truth_publisher(session)
    offset = -1000.0  # the fake vehicle's clock: ours minus 1000 s
    sent: dict[int, float] = {}  # truth j (v01 at x = j / 100) -> its time, our clock
    frames: list[tuple[float, msg.MocapBatch]] = []
    for _ in range(2000):  # until the service is up: truths at x = 0 (not counted below)
        pub.put(_batch(0, time.monotonic() + offset, 0.0))
        time.sleep(0.005)  # the fake vehicle's pace, 200 Hz, while it waits for the first frame
        if sub.try_recv() is not None:
            break
    else:
        raise AssertionError(f"no mocap frame in 10 s of truths\n{a.log('mocap')}")
    t_next = time.monotonic()
    for j in range(1, 151):
        now = time.monotonic()
        pub.put(_batch(j, now + offset, j / 100.0))
        sent[j] = now
        t_next = max(t_next + 0.012, now)
        while time.monotonic() < t_next:  # collect frames (receipt time to ~0.5 ms) meanwhile
            s = sub.try_recv()
            if s is None:
                time.sleep(0.0005)  # the fake vehicle's 12 ms pace, polling for frames meanwhile
                continue
            frames.append((time.monotonic(), msg.decode(s.payload.to_bytes(), msg.MocapBatch)))
    pub.undeclare()
    stamps: dict[int, set[float]] = {}
    first_rx: dict[int, float] = {}
    for rx, f in frames:
        assert len(f.ts) == len(f.ids), "a batch without per-row capture times"
        for vid, row, ts in zip(f.ids, f.rows, f.ts, strict=True):
            if vid != "v01":
                continue
            j = round(row[0] * 100.0)
            assert abs(row[0] * 100.0 - j) < 0.1, row  # 0.1 mm noise, 1 cm between truths
            stamps.setdefault(j, set()).add(ts)
            first_rx.setdefault(j, rx)
    shared = [j for j, s in stamps.items() if j in sent]
    assert len(shared) > 50, f"only {len(shared)} truths measured"
    for j in shared:
        assert len(stamps[j]) == 1, (j, sorted(stamps[j]))  # one stamp per truth
        ts = next(iter(stamps[j]))
        assert sent[j] <= ts <= first_rx[j], (j, sent[j], ts, first_rx[j])
    repeated = sum(1 for _, f in frames for vid in f.ids if vid == "v01") - len(stamps)
    assert repeated > 20, "truths at 12 ms should be measured by more than one 5 ms frame"
    # the per-vehicle key carries the same stamp as the batch, frame by frame (seq)
    by_seq = {
        sq: ts
        for _, f in frames
        for vid, sq, ts in zip(f.ids, f.seqs, f.ts, strict=True)
        if vid == "v01"
    }
    checked = 0
    while (s := poses.try_recv()) is not None:
        p = msg.decode(s.payload.to_bytes(), msg.MocapPose)
        if p.seq in by_seq:
            assert p.t == by_seq[p.seq], p
            checked += 1
    assert checked > 20, "the per-vehicle pose key published too few frames"
    assert all(math.isfinite(t) for t in by_seq.values())
    assert a.alive("mocap"), a.log("mocap")


# --- the pieces, without processes ---------------------------------------------------------------


def test_clock_map_takes_the_quickest_delivery_and_follows_a_new_clock() -> None:
    from mocap.service import CLOCK_WINDOW, ClockMap

    cm = ClockMap()
    # truths valid at t (their clock = ours - 1000 s), delivered after 3, 1, 2 ms
    assert cm.update(1000.003, 0.0) == pytest.approx(1000.003)
    assert cm.update(1000.006, 0.005) == pytest.approx(1000.001)
    assert cm.update(1000.012, 0.010) == pytest.approx(1000.001)  # the quickest one stays
    # the vehicle process stalled 0.5 s and re-anchored: its clock now lags ours by 0.5 s more;
    # within two windows the map follows it
    t, rx = 0.010, 1000.012
    for _ in range(int(2.5 * CLOCK_WINDOW / 0.005)):
        t += 0.005
        rx = 1000.5 + t + 0.002
        off = cm.update(rx, t)
    assert off == pytest.approx(1000.502)
    # a restarted process (its clock starts again near 0): a fresh map at once
    assert cm.update(rx + 0.005, 0.001) == pytest.approx(rx + 0.004)


def test_a_stepping_clock_map_does_not_read_as_a_racing_vehicle() -> None:
    """The clock map steps back by 4.9 ms when a quicker truth delivery comes in: two frames 5 ms
    of motion apart are stamped 0.1 ms apart. The ground station's estimator keeps the velocity
    (1 m/s, not the 7 m/s that b r / dt would make of it, beyond the lost-control margin)."""
    import numpy as np

    from arena import estimator, offboard

    ob, op = offboard.OFFBOARD_STATE.new(1)[0], offboard.OFFBOARD_PARAMS.new(1)[0]
    frame = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    for k in range(200):  # 1 s at 200 Hz, 1 m/s along x
        frame[0] = 0.005 * k
        estimator.on_frame(ob, op, frame, 0.005 * k)
    assert ob["vel"][0] == pytest.approx(1.0, abs=1e-6)
    t = 0.005 * 199
    frame[0] += 0.005
    estimator.on_frame(ob, op, frame, t + 0.0001)  # stamped 0.1 ms after the last
    assert ob["vel"][0] == pytest.approx(1.0, abs=0.01)
    assert ob["pos"][0] == pytest.approx(frame[0], abs=0.003)
    for k in range(1, 40):  # the stamps go on 5 ms apart from the new mapping
        frame[0] += 0.005
        estimator.on_frame(ob, op, frame, t + 0.0001 + 0.005 * k)
        assert abs(ob["vel"][0] - 1.0) < 0.3
    assert ob["vel"][0] == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize(
    "offsets", [(0.030, 0.026), (0.010, 0.004, 0.001), (0.030, 0.030)], ids=["step", "fall", "same"]
)
def test_a_fresh_clock_map_does_not_read_as_a_racing_vehicle(offsets) -> None:
    """Right after a mocap or router restart a clock map's offset falls as quicker truth
    deliveries come in (here by up to 30 ms in the first frames), so the restart window's stamps
    step back or crowd together. Its two-point velocity must not make 5-10 m/s of a vehicle
    moving at 1 m/s: no estimate beyond 1.3 m/s, and within 0.1 m/s once mocap is trusted."""
    import numpy as np

    from arena import estimator, offboard

    ob, op = offboard.OFFBOARD_STATE.new(1)[0], offboard.OFFBOARD_PARAMS.new(1)[0]
    frame = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    for k in range(60):  # 1 m/s along x, a frame every 5 ms
        frame[0] = 0.005 * k
        off = offsets[k] if k < len(offsets) else 0.0
        estimator.on_frame(ob, op, frame, 10.0 + 0.005 * k + off)
        assert abs(ob["vel"][0]) <= 1.3, (k, ob["vel"][0])
        if ob["n_frames"] > op["recovery_frames"]:  # recovered: mocap trusted again
            assert ob["vel"][0] == pytest.approx(1.0, abs=0.1), k
    assert ob["n_frames"] > 40  # one window restart at most


def test_batch_capture_times_are_validated_and_optional() -> None:
    rows = [(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0)] * 2
    good = msg.MocapBatch(t=1.0, ids=IDS, seqs=[1, 2], rows=rows, ts=[0.99, 0.995])
    assert msg.decode(msg.encode(good), msg.MocapBatch) == good
    for ts in ([0.99], [0.99, math.nan], [math.inf, 0.99]):
        bad = msg.MocapBatch(t=1.0, ids=IDS, seqs=[1, 2], rows=rows, ts=ts)
        with pytest.raises(msg.RejectedMessage):
            msg.decode(msg.encode(bad), msg.MocapBatch)
    # a sender without the field (older version): decodes, every row captured at t
    old = msg.encode({"type": "pose-batch", "t": 1.0, "ids": IDS, "seqs": [1, 2], "rows": rows,
                      "schema": msg.SCHEMA})  # fmt: skip
    b = msg.decode(old, msg.MocapBatch)
    assert b.ts == [] and msg.capture_times(b) == [1.0, 1.0]
    assert msg.capture_times(good) == [0.99, 0.995]


@pytest.mark.parametrize(
    ("model", "sigma"),
    [((), 1e-4), (("--model", "mocap_pos_noise=0.01", "--model", "mocap_att_noise_deg=0"), 0.01)],
    ids=["default", "model"],
)
@pytest.mark.live
def test_mocap_measures_with_the_model_noise(tmp_path, model, sigma) -> None:
    """`arena mocap --model` measures with the error model's noise, as the simulator takes it from
    a campaign's [vehicle] (what `arena up --model` and live campaigns pass it); without a model,
    Sec. II-C's 0.1 mm. The spread of x over ~300 frames of a vehicle held still is the noise
    (standard error of a sample sigma over 300 frames: 4 %; tolerance 25 %)."""
    a = LiveArena(tmp_path, arena=ARENA)
    session = None
    try:
        a.start_router()
        a.start("mocap", "mocap", *model)
        session = a.session_as("campaign")
        sub = _frames(session)
        with FakeVehicle(session, period=0.005):
            xs = []
            while len(xs) < 300:
                _, f = _next_frame(sub)
                x = _rows(f).get("v01")
                if x is not None:
                    xs.append(x)
        mean = sum(xs) / len(xs)
        spread = math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1))
        assert spread == pytest.approx(sigma, rel=0.25)
        assert abs(mean) < 5 * sigma
    finally:
        if session is not None:
            session.close()
        a.close()
