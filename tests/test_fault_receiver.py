"""Faults are checked where they arrive: the key and the payload agree, the target is a live
vehicle (or the arena, for fleet-wide kinds only), the times are finite, bounded and near now, a
flood is rate-limited, and the state stays bounded (channels.faults.Receiver and FaultTable).

The pieces run without processes; the ``live`` tests put the hostile events of a real operator on
a real fleet (and an in-process dashboard), time ``arena inject --for`` in mocap frames, and try
`arena inject` on a vehicle that does not exist.
"""

from __future__ import annotations

import math
import subprocess
import time

import msgspec
import pytest
from live_helpers import ARENA, ROOT, LiveArena, Viewer, free_port, wait_for

from channels import faults, keys
from channels import messages as msg

NOW = 1_000_000.0
LIVE = {"v01", "v02"}.__contains__


def _payload(**kw) -> bytes:
    """A schema-valid fault event, as a hostile operator would build it."""
    d = dict(type="fault", id="abc", kind="occlusion", target="v01", t=NOW, schema=2)
    d.update(kw)
    return msgspec.msgpack.encode(d)


def _accept(rx: faults.Receiver, key: str, payload: bytes, now: float = NOW):
    return rx.accept(key, payload, now, LIVE)


@pytest.mark.parametrize(
    "key, fields, why",
    [
        ("arena/fma/fault/zzz/whatever", dict(kind="kill", target=""), "does not say"),
        ("arena/fma/fault/kill/v02", dict(kind="kill", target="v01"), "does not say"),
        ("arena/fma/fault/occlusion/all", dict(kind="occlusion", target=""), "needs a vehicle"),
        ("arena/fma/fault/kill/all", dict(kind="kill", target=""), "needs a vehicle"),
        ("arena/fma/fault/mocap_outage/v01", dict(kind="mocap_outage"), "fleet-wide"),
        ("arena/fma/fault/occlusion/v09", dict(target="v09"), "no vehicle 'v09'"),
        ("arena/fma/fault/occlusion/v01", dict(t=1e300), "from this clock"),
        ("arena/fma/fault/occlusion/v01", dict(t=math.nan), "not finite"),
        ("arena/fma/fault/occlusion/v01", dict(t=NOW - 60.0), "from this clock"),
        ("arena/fma/fault/occlusion/v01", dict(duration=1e300), "over"),
        ("arena/other/fault/occlusion/v01", dict(), "arena"),
    ],
)
def test_mismatched_or_insane_faults_are_refused_and_counted(key, fields, why):
    logged: list[str] = []
    rx = faults.Receiver("fma", log=logged.append)
    assert _accept(rx, key, _payload(**fields)) is None
    assert rx.rejected == 1 and why in logged[0], logged


def test_a_believed_fault_takes_effect_at_its_arrival():
    rx = faults.Receiver("fma")
    ev = _accept(rx, "arena/fma/fault/occlusion/v01", _payload(t=NOW - 2.0, duration=1.0), NOW)
    assert isinstance(ev, faults.Fault) and ev.t == NOW  # --for counts from here
    tab = faults.FaultTable()
    tab.apply(ev)
    assert not tab.expire(NOW + 0.999) and tab.any("occlusion", "v01")
    assert tab.expire(NOW + 1.0) and not tab.any("occlusion", "v01")
    glob = _accept(rx, "arena/fma/fault/mocap_outage/all", _payload(kind="mocap_outage", target=""))
    assert glob is not None and glob.target == ""
    clear = msgspec.msgpack.encode(dict(type="clear", target="v01", schema=2))
    assert isinstance(_accept(rx, "arena/fma/fault/clear/v01", clear), faults.Clear)
    assert _accept(rx, "arena/fma/fault/clear/all", clear) is None  # a clear's key agrees too


def test_a_flood_is_rate_limited_and_the_table_stays_bounded():
    rx = faults.Receiver("fma")
    tab = faults.FaultTable()
    t0 = time.monotonic()
    for i in range(20_000):
        ev = _accept(
            rx, "arena/fma/fault/occlusion/v02", _payload(id=f"f{i}", target="v02", duration=0.5)
        )
        if ev is not None:
            tab.apply(ev)
    elapsed = time.monotonic() - t0
    believed = 20_000 - rx.rejected
    assert believed <= faults.BURST + faults.RATE * elapsed + 1, (believed, elapsed)
    assert rx.refused["flood"] == rx.rejected
    assert len(tab.faults) <= faults.MAX_ACTIVE
    # the ends are a heap: nothing due costs nothing, everything due goes at once
    assert not tab.expire(NOW + 0.4) and tab.expire(NOW + 0.5) and tab.active() == []
    for _ in range(3 * faults.REMEMBERED):  # ended ids are remembered, boundedly
        tab.apply(faults.make_fault("occlusion", "v01", 1.0, t=NOW))
        tab.apply(faults.make_clear("occlusion", "v01"))
    assert len(tab.ended) == faults.REMEMBERED and tab.active() == []


def test_the_table_holds_at_most_max_active_faults():
    tab = faults.FaultTable()
    for _ in range(faults.MAX_ACTIVE + 10):
        tab.apply(faults.make_fault("latency", "v01", delay=0.001, t=NOW))
    assert len(tab.active()) == faults.MAX_ACTIVE and tab.full == 10


def test_a_late_joiners_list_is_checked_too():
    ok = faults.make_fault("occlusion", "v01", 10.0, t=NOW - 5.0)
    faults.check_fault(ok, NOW, LIVE, issued=False)  # took effect 5 s ago elsewhere: in force
    for bad in (
        faults.make_fault("occlusion", "v01", 1.0, t=NOW - 5.0),  # over
        faults.make_fault("occlusion", "v01", 10.0, t=NOW + 60.0),  # from the future
        faults.make_fault("occlusion", "v07", 10.0, t=NOW),  # nobody
    ):
        with pytest.raises(faults.BadFault):
            faults.check_fault(bad, NOW, LIVE, issued=False)


def test_the_cli_refuses_a_duration_beyond_the_bound():
    with pytest.raises(faults.BadFault, match="at most"):
        faults.make_fault("occlusion", "v01", 1e9)


# ------------------------------------------------------------------------------ live


def _frames_without(arena: LiveArena, vid: str, run, out=()):
    """Mocap frame times around ``run()``: (last frame showing vid before its gap, first after)."""
    import zenoh

    session = arena.session_as("observer")
    sub = session.declare_subscriber(
        keys.batch(arena.arena, keys.MOCAP_SOURCE, "mocap"), zenoh.handlers.FifoChannel(100_000)
    )
    try:
        frames: list[tuple[float, bool]] = []

        def drain() -> None:
            while (s := sub.try_recv()) is not None:
                b = msg.decode(s.payload.to_bytes(), msg.MocapBatch)
                frames.append((b.t, vid in b.ids))

        wait_for(lambda: (drain(), len(frames) > 20)[1], 30.0, "mocap frames")
        run()

        def back() -> bool:
            drain()
            hidden = [i for i, (_, seen) in enumerate(frames) if not seen]
            return bool(hidden) and any(seen for _, seen in frames[hidden[-1] + 1 :])

        wait_for(back, 30.0, f"{vid} hidden and back", details=lambda: (len(frames), out))
        hidden = [i for i, (_, seen) in enumerate(frames) if not seen]
        assert hidden == list(range(hidden[0], hidden[-1] + 1)), "one gap"
        return frames[hidden[0] - 1][0], frames[hidden[-1] + 1][0]
    finally:
        session.close()


@pytest.mark.live
def test_for_lasts_its_time_within_one_mocap_frame(tmp_path):
    """`arena inject occlusion v01 --for 1.0`: v01 is missing from the mocap frames for 1.0 s,
    give or take one 200 Hz frame, counted from when the fault took effect (the time the CLI
    spends opening its session and finding the routes does not come off it)."""
    arena = LiveArena(tmp_path)
    try:
        ids = arena.start_fleet(2, "hover")  # v02 keeps the frames coming while v01 is hidden
        arena.wait(lambda: arena.all_flying(ids), 120.0, "fleet flying")
        cli = [*ARENA, "inject", "occlusion", "v01", "--for", "1.0", "--connect", arena.endpoint]
        out = []

        def run() -> None:
            out.append(subprocess.run(cli, cwd=ROOT, env=arena.env, capture_output=True))
            assert out[-1].returncode == 0, out

        before, after = _frames_without(arena, "v01", run, out)
        hidden = after - before - 1 / 200  # the frames without v01
        print(f"v01 hidden for {hidden:.4f} s")
        assert abs(hidden - 1.0) <= 1 / 200 + 0.002, hidden
    finally:
        arena.close()


@pytest.mark.live
def test_hostile_faults_are_refused_and_the_dashboard_keeps_rendering(tmp_path):
    """Item by item, with an operator's valid credential: a kill with no target on a key that
    names neither its kind nor a vehicle, a fault from the year 10^292, 20 000 valid faults in a
    burst, and an occlusion of a vehicle that does not exist. No vehicle leaves offboard flight;
    the services and an in-process dashboard refuse and count them; the dashboard renders on for
    its viewer (and draws nothing while it has none)."""
    from dashboard.app import Dashboard

    arena = LiveArena(tmp_path)
    dash = viewer = None
    try:
        ids = arena.start_fleet(2, "hover")
        arena.wait(lambda: arena.all_flying(ids), 120.0, "fleet flying")
        dash = Dashboard(arena.session_as("operator"), arena.arena, port=free_port()).start()
        wait_for(lambda: {"vehicle/v01", "vehicle/v02"} <= dash.alive, 30.0, "dashboard fleet")
        passes = dash.passes
        wait_for(lambda: dash.passes > passes + 30, 30.0, "the dashboard's loop running")
        assert dash.frames == 0  # no browser on the page: nothing drawn
        viewer = Viewer(dash.port)
        wait_for(lambda: dash.frames > 30 and viewer.received > 30, 30.0, "frames for a viewer")
        since = {v: arena.clock(v) for v in ids}
        op = arena.writer(keys.fault(arena.arena, "kill", "v01"))  # an operator's session
        raw = dict(type="fault", kind="kill", target="", id="k1", t=time.time(), schema=2)
        op.put(f"arena/{arena.arena}/fault/zzz/whatever", msgspec.msgpack.encode(raw))
        far = faults.make_fault("occlusion", "v01", 1.0, source="test", t=1e300)
        op.put(faults.event_key(arena.arena, far), faults.encode(far))
        ghost = faults.make_fault("occlusion", "v09", 1.0, source="test")
        op.put(faults.event_key(arena.arena, ghost), faults.encode(ghost))
        flood_key = keys.fault(arena.arena, "latency", "v02")
        for _ in range(20_000):
            f = faults.make_fault("latency", "v02", 0.5, delay=0.001, source="test")
            op.put(flood_key, faults.encode(f))
        frames0 = dash.frames
        arena.holds(
            lambda: all(arena.tel[v].phase == "offboard" for v in ids), ids, 3.0, "still offboard"
        )
        assert not any(arena.entered(v, "emergency_hover", since[v]) for v in ids), arena.seen()
        assert all(arena.alive(n) for n in arena.procs), arena.logs()
        for name in ("mocap", "offboard", "v01"):
            assert "refusing fault events" in arena.log(name), arena.log(name)
        assert "refusing fault events (over the rate limit)" in arena.log("mocap")
        wait_for(lambda: dash.frames > frames0 + 30, 30.0, "the dashboard rendering on")
        assert dash.receiver.refused["bad"] >= 3 and dash.receiver.refused["flood"] > 0
        assert not [e for e in dash.errors if "render loop" in e], dash.errors
        logged = {(e.kind, e.target) for e in dash.fleet.log.entries}
        assert ("kill", "") not in logged and ("occlusion", "v09") not in logged, logged
        assert not any(f.kind in ("kill", "occlusion") for f in dash.table.active())
    finally:
        if viewer is not None:
            viewer.close()
        if dash is not None:
            dash.stop()
        arena.close()


@pytest.mark.live
def test_inject_on_an_unknown_vehicle_fails_with_one_line(tmp_path):
    arena = LiveArena(tmp_path)
    try:
        ids = arena.start_fleet(1, "hover")
        arena.wait(lambda: arena.all_flying(ids), 120.0, "v01 flying")
        cli = [*ARENA, "inject", "occlusion", "v3", "--for", "1", "--connect", arena.endpoint]
        r = subprocess.run(cli, cwd=ROOT, env=arena.env, capture_output=True, text=True)
        assert r.returncode == 2 and r.stdout == "", (r.returncode, r.stdout)
        assert r.stderr.strip().count("\n") == 0 and "no vehicle 'v3' is alive" in r.stderr
        arena.holds(
            lambda: all(arena.tel[v].phase == "offboard" for v in ids), ids, 1.0, "v01 untouched"
        )
    finally:
        arena.close()
