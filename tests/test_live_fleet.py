"""The live fleet: real `arena` processes and a real router on loopback, one free port per test
(marked ``live``), and the pieces they are made of, without processes (fast).

No wall-clock performance thresholds: the timeouts below only bound how long we wait.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import time

import msgspec
import pytest

from arena.launcher import ARENA
from channels import fault_board
from tests.live_helpers import ROOT, LiveArena, impact_speed, run_tool, wait_for

TAKEOFF = 60.0  # s allowed for start-up (compile/cache load), 2 s calibration and the climb


@pytest.fixture(scope="module")
def compiled():
    """Compile (or load) every live kernel once, before processes race to do it."""
    from arena import ground, vehicle_process
    from mocap import service

    vehicle_process.warm_up()
    ground.warm_up()
    f = service.Subjects()
    service.measure_all(f.ms, f.mp, f.pos, f.quat, f.have, f.out, f.seen)


@pytest.fixture
def arena(tmp_path, compiled):
    a = LiveArena(tmp_path)
    try:
        yield a
    finally:
        a.close()


def _fly(arena: LiveArena, n: int, mission: str = "hover", **kw) -> list[str]:
    ids = arena.start_fleet(n, mission, **kw)
    arena.wait(lambda: arena.all_flying(ids), TAKEOFF, f"{ids} flying under offboard control")
    return ids


@pytest.mark.live
def test_fleet_takes_off_and_flies_circles(arena):
    ids = _fly(arena, 3, "circle", per_process=2)  # v01 + v02 share a process, v03 alone
    # they keep moving under offboard control: truth speed near the mission's 1 m/s, 3 s on
    arena.run_on(ids, 3.0, "3 s of the circle mission")
    for vid in ids:
        tail = arena.truth[vid][-100:]
        v = sum(math.hypot(s.vx, s.vy) for s in tail) / len(tail)
        assert 0.5 < v < 1.5, (vid, v)
        assert arena.tel[vid].phase == "offboard"
        assert math.isfinite(arena.tel[vid].cmd_latency_ms)
    # `arena status` lists the fleet from liveliness
    out = run_tool([*ARENA, "status", "--connect", arena.endpoint], arena.env)
    for vid in ids:
        assert vid in out.stdout and "offboard" in out.stdout
    # and, with --json, whether each is on schedule: late steps since start, command latency
    out = run_tool([*ARENA, "status", "--json", "--connect", arena.endpoint], arena.env)
    rows = {r["id"]: r for r in json.loads(out.stdout)}
    for vid in ids:
        r = rows[vid]
        assert 0.0 <= r["late_fraction"] < 0.01, r
        assert 0.0 < r["cmd_latency_ms"] < 20.0, r
    for name in arena.procs:
        assert arena.alive(name), arena.log(name)


@pytest.mark.live
def test_mocap_kill9_every_vehicle_emergency_lands_idle(arena):
    ids = _fly(arena, 3, "hover")
    arena.run_on(ids, 1.0, "1 s of hover before the kill")
    arena.kill("mocap", signal.SIGKILL)
    t_kill = time.monotonic()
    arena.wait(
        lambda: all(
            any(
                tr.dst == "emergency_hover" and tr.reason == "mocap_lost"
                for tr in arena.tel[v].transitions
            )
            for v in ids
        ),
        5.0,
        "every vehicle in emergency hover (mocap lost)",
    )
    arena.wait(
        lambda: all(arena.tel[v].phase == "idle" for v in ids),
        15.0,
        "every vehicle idle after the crash landing",
    )
    assert time.monotonic() - t_kill > 2.0  # 2 s of emergency hover came first
    idle_at = {v: max(tr.t for tr in arena.tel[v].transitions if tr.dst == "idle") for v in ids}
    arena.wait(
        lambda: all(arena.truth[v] and arena.truth[v][-1].t > idle_at[v] for v in ids),
        10.0,
        "truth of every vehicle from after its idle transition",
    )
    for v in ids:
        dsts = [tr.dst for tr in arena.tel[v].transitions]
        assert dsts[-3:] == ["emergency_hover", "crash_landing", "idle"], (v, dsts)
        assert arena.truth[v][-1].z == 0.0  # on the floor
        s = impact_speed(arena.truth[v])
        assert s < 2.0, (v, s)
    for name in arena.procs:
        if name != "mocap":
            assert arena.alive(name), arena.log(name)
    # mocap restarted: the ground station sees them again and flies them off the floor
    arena.start("mocap", "mocap")
    arena.wait(lambda: arena.all_flying(ids), TAKEOFF, "fleet flying again")


@pytest.mark.live
def test_killed_vehicle_leaves_status_others_fly_on(arena):
    from arena.commands import fleet_status

    def without(vid: str) -> tuple[list[str]] | None:
        """(the ids `arena status` lists,) once vid is not among them."""
        ids = [r["id"] for r in fleet_status(arena.session, arena.arena, listen_s=0.0)]
        return None if vid in ids else (ids,)

    _fly(arena, 3, "hover")
    arena.kill("v02", signal.SIGKILL)
    (rows,) = wait_for(
        lambda: without("v02"), 1.0, "v02 gone from `arena status` within 1 s of kill -9"
    )
    assert sorted(rows) == ["v01", "v03"]
    # the fault API's kill does the same from inside the vehicle process
    from channels import fault_board

    fault_board.inject(arena.session, arena.arena, "kill", "v03", source="test")
    wait_for(lambda: without("v03"), 2.0, "v03 gone within 2 s of the kill fault")
    arena.holds(lambda: arena.phases(["v01"]) == {"v01": "offboard"}, ["v01"], 2.0, "v01 flies on")


BAD = [
    b"",
    b"\xff\xfe garbage \x00",
    b"\x89\xa3seq",  # truncated msgpack map
    msgspec.msgpack.encode(
        {
            "type": "cmd",
            "seq": 10**15,
            "c": 9.81,
            "p": 0,
            "q": 0,
            "r": 0,
            "mocap_ok": True,
            "schema": 99,
        }
    ),  # wrong schema version
    msgspec.msgpack.encode({"type": "telemetry", "seq": 1}),  # wrong message type
    msgspec.msgpack.encode(
        {
            "type": "cmd",
            "seq": 10**15,
            "c": float("nan"),
            "p": 0.0,
            "q": 0.0,
            "r": 0.0,
            "mocap_ok": True,
        }
    ),  # NaN
    msgspec.msgpack.encode(
        {"type": "cmd", "seq": 10**15, "c": 1e9, "p": 0.0, "q": 0.0, "r": 0.0, "mocap_ok": True}
    ),  # out of range
]
BAD_UPDATES = [
    b"\x00\x01\x02",
    msgspec.msgpack.encode(
        {
            "type": "update",
            "seq": 10**15,
            "x": float("nan"),
            "y": 0.0,
            "z": 1.0,
            "vx": 0.0,
            "vy": 0.0,
            "vz": 0.0,
            "phi": 0.0,
            "theta": 0.0,
            "psi": 0.0,
        }
    ),
    msgspec.msgpack.encode({"type": "update", "seq": 10**15, "x": 0.0}),  # missing fields
]


@pytest.mark.live
def test_bad_payloads_rejected_counted_nothing_crashes(arena):
    from channels import keys
    from channels import messages as msg

    ids = _fly(arena, 2, "hover")
    before = {v: arena.tel[v] for v in ids}
    puts = [(keys.cmd, p) for p in BAD] + [(keys.update, p) for p in BAD_UPDATES]
    for i, (key, payload) in enumerate(puts):  # one at a time: each is counted as it arrives
        arena.put(key(arena.arena, "v01"), payload)
        arena.wait(
            lambda i=i: arena.tel["v01"].rejected_decode - before["v01"].rejected_decode >= i + 1,
            5.0,
            f"bad payload {i} ({payload[:24]!r} on {key.__name__}) counted in telemetry",
        )
    # a well-formed command from a ground credential that is not the vehicle's owner: refused
    arena.put(
        keys.cmd(arena.arena, "v01"),
        msg.encode(msg.Command(seq=2**40, c=0.0, p=5.0, q=5.0, r=0.0, mocap_ok=True)),
    )
    n_bad = len(BAD) + len(BAD_UPDATES)
    arena.wait(
        lambda: (
            arena.tel["v01"].rejected_decode - before["v01"].rejected_decode >= n_bad
            and arena.tel["v01"].foreign > before["v01"].foreign
        ),
        5.0,
        "rejections counted in telemetry",
    )
    # garbage on the mocap and telemetry keys: the services refuse it and fly on
    arena.put(keys.mocap(arena.arena, "v02"), b"not a pose")
    arena.put(keys.telemetry(arena.arena, "v02"), b"not telemetry")
    arena.put(keys.batch(arena.arena, "v02", "telemetry"), b"not a telemetry batch")
    arena.put(keys.truth(arena.arena, "v02"), b"\x93\x01\x02")
    arena.run_on(ids, 1.0, "1 s of flight after the garbage")
    t = arena.tel["v01"]
    assert t.rejected_decode - before["v01"].rejected_decode == n_bad
    assert t.foreign - before["v01"].foreign == 1 and t.stale_cmd == before["v01"].stale_cmd
    assert arena.tel["v02"].rejected_decode == before["v02"].rejected_decode
    for v in ids:
        assert arena.tel[v].phase == "offboard" and arena.tel[v].z > 0.7
    for name in arena.procs:
        assert arena.alive(name), arena.log(name)


@pytest.mark.live
def test_cmd_cut_fault_emergency_then_clear_back_to_offboard(arena):

    ids = _fly(arena, 2, "hover")
    t0 = {v: arena.clock(v) for v in ids}
    f = fault_board.inject(arena.session, arena.arena, "command_loss", "v01", source="test")
    arena.wait(
        lambda: arena.entered("v01", "emergency_hover", t0["v01"], "command_timeout"),
        5.0,
        "v01 emergency",
    )
    # a late joiner sees the fault in the listing
    listed = fault_board.fetch_faults(arena.session, arena.arena, timeout=1.0)
    assert [x.id for x in listed] == [f.id]
    arena.holds(  # the fault holds until it is cleared; only v01's link is cut
        lambda: (
            arena.tel["v01"].phase != "offboard"
            and not arena.entered("v02", "emergency_hover", t0["v02"])
        ),
        ids,
        0.5,
        "v01 kept off offboard control, v02 not in emergency",
    )
    fault_board.clear(arena.session, arena.arena, fault_id=f.id, source="test")
    arena.wait(
        lambda: arena.entered("v01", "offboard", t0["v01"], "cause_cleared"), 5.0, "v01 back"
    )
    assert arena.truth["v01"][-1].z > 0.5  # recovered in the air
    assert fault_board.fetch_faults(arena.session, arena.arena, timeout=1.0) == []
    # added latency on the command link is applied inside the sender's transport
    f = fault_board.inject(arena.session, arena.arena, "latency", "v02", delay=0.03, source="test")
    arena.wait(lambda: arena.tel["v02"].cmd_latency_ms > 25.0, 5.0, "30 ms more latency")
    assert arena.tel["v02"].phase == "offboard"
    fault_board.clear(arena.session, arena.arena, fault_id=f.id, source="test")
    arena.wait(lambda: arena.tel["v02"].cmd_latency_ms < 25.0, 5.0, "latency back to normal")


@pytest.mark.live
def test_occlusion_outage_and_mocap_crash_recover(arena):

    ids = _fly(arena, 2, "hover")
    t0 = arena.clock("v02")
    fault_board.inject(arena.session, arena.arena, "occlusion", "v02", 0.5, source="test")
    arena.wait(lambda: arena.entered("v02", "emergency_hover", t0, "mocap_lost"), 5.0, "v02 em.")
    arena.wait(lambda: arena.entered("v02", "offboard", t0), 5.0, "v02 recovered")
    assert not arena.entered("v01", "emergency_hover", t0)
    for kind in ("mocap_outage", "mocap_crash"):  # a crash silences the service entirely
        t0 = {v: arena.clock(v) for v in ids}
        fault_board.inject(arena.session, arena.arena, kind, "", 0.6, source="test")
        arena.wait(
            lambda t0=t0: all(
                arena.entered(v, "emergency_hover", t0[v], "mocap_lost") for v in ids
            ),
            5.0,
            f"all in emergency ({kind})",
        )
        arena.wait(
            lambda t0=t0: all(arena.entered(v, "offboard", t0[v]) for v in ids),
            5.0,
            f"all recovered ({kind})",
        )
    assert arena.alive("mocap")


@pytest.mark.live
def test_data_cut_lands_with_regular_controller(arena):

    _fly(arena, 2, "hover")
    t0 = arena.clock("v01")
    n0 = len(arena.truth["v01"])
    f = fault_board.inject(arena.session, arena.arena, "data_loss", "v01", source="test")
    # telemetry from v01 stops; the ground station lands it normally (Sec. III)
    arena.wait(lambda: arena.truth["v01"][-1].z == 0.0, 15.0, "v01 landed")
    arena.pump()
    descent = arena.truth["v01"][n0:]
    s = impact_speed(descent)
    assert s < 1.0, [(round(x.t, 3), round(x.z, 3), round(x.vz, 2)) for x in descent[-60:]]
    fault_board.clear(arena.session, arena.arena, fault_id=f.id, source="test")
    arena.wait(
        lambda: arena.tel["v01"].t > 0 and arena.tel["v01"].update_age < 0.5,
        10.0,
        "v01 data link back",
    )
    # landed by the ground station, not by the fail-safe's crash landing
    assert not arena.entered("v01", "crash_landing", t0)
    assert not arena.entered("v01", "motors_off", t0)
    arena.wait(lambda: arena.all_flying(["v01"]), 20.0, "v01 flying again")
    assert arena.truth["v02"][-1].z > 0.7  # the other vehicle flew on


@pytest.mark.live
def test_data_cut_of_8_s_lands_then_flies_again_after_the_gate_cut_the_motors(arena):
    """`arena inject data-loss v01 --for 8`: the ground station lands v01 with the regular
    controller (Sec. III) and stops commanding it; v01's own entry gate then cuts its motors on
    the floor (no commands: command timeout; its last update over 2 s old: gate_update_age).
    Once the data link is back, the ground station flies it again from motors_off."""
    _fly(arena, 2, "hover")
    t0 = arena.clock("v01")
    fault_board.inject(arena.session, arena.arena, "data_loss", "v01", 8.0, source="test")
    arena.wait(lambda: arena.truth["v01"][-1].z == 0.0, 15.0, "v01 landed")
    arena.wait(
        lambda: arena.entered("v01", "motors_off", t0, "gate_update_age"),
        30.0,
        "v01 reporting again, its gate having cut its motors on the floor",
    )
    assert not arena.entered("v01", "crash_landing", t0)  # landed by the ground station
    arena.wait(lambda: arena.all_flying(["v01"]), 30.0, "v01 flying again")
    assert arena.entered("v01", "offboard", t0, "cause_cleared")
    assert arena.truth["v02"][-1].z > 0.7  # the other vehicle flew on


@pytest.mark.live
def test_a_vehicle_circling_into_the_net_is_caught_falls_and_stays_down(arena):
    """v01's circle (radius 1.2 m about a centre 1.2 m short of its pad at x = -3 m) reaches
    x = -5.4 m, through the net. The ground station finds it outside the arena volume and
    sends the mocap-lost flag, so its fail-safe takes over; the net catches it, it falls, and it
    stays down, not commanded, while v02 circles on. It is never offboard in the net."""
    ids = _fly(arena, 2, "circle", offboard_args=("--radius", "1.2"))
    t0 = arena.clock("v01")

    def in_net():
        return next((s for s in arena.truth["v01"] if abs(s.x) >= 5.0 - 1e-9), None)

    arena.wait(in_net, 30.0, "v01 in the net")
    caught = in_net()
    assert caught.x == -5.0
    arena.wait(lambda: arena.truth["v01"][-1].z == 0.0, 10.0, "v01 fallen to the floor")
    assert arena.truth["v01"][-1].x == -5.0  # below where it was caught
    assert arena.entered("v01", "emergency_hover", t0, "mocap_lost")  # the ground's flag
    arena.holds(
        lambda: arena.truth["v01"][-1].z == 0.0 and arena.tel["v01"].phase != "offboard",
        ["v01"],
        3.0,
        "v01 stays down, off offboard control",
    )
    late = [x for x in arena.tel_history["v01"] if x.t >= caught.t and x.phase == "offboard"]
    assert late == [], late[:3]
    assert arena.all_flying([ids[1]])
    said = arena.log("offboard")  # the operator is told, once
    assert said.count("v01 out of control") == 1 and "v02 out of control" not in said, said


@pytest.mark.live
def test_offboard_killed_and_restarted_takes_the_fleet_back(arena):
    ids = _fly(arena, 2, "hover")
    t0 = {v: arena.clock(v) for v in ids}
    arena.kill("offboard", signal.SIGKILL)
    arena.wait(
        lambda: all(arena.entered(v, "emergency_hover", t0[v], "command_timeout") for v in ids),
        5.0,
        "fail-safe on command loss",
    )
    arena.start("offboard", "offboard", "--mission", "hover")
    arena.wait(
        lambda: all(arena.entered(v, "offboard", t0[v]) for v in ids) and arena.all_flying(ids),
        TAKEOFF,
        "the new ground station flies them",
    )


@pytest.mark.live
def test_router_killed_fail_safe_then_resume(arena):
    ids = _fly(arena, 2, "hover")
    arena.kill("router", signal.SIGKILL)
    # nobody can hear the vehicles now; restart the router on the same port. The sleep is the
    # outage under test: six times the vehicles' 50 ms command timeout
    time.sleep(0.3)
    arena.start_router()
    arena.wait(
        lambda: all(
            any(
                tr.dst == "emergency_hover" and tr.reason == "command_timeout"
                for tr in arena.tel[v].transitions
            )
            for v in ids
        ),
        20.0,
        "vehicles report the fail-safe after reconnecting",
    )
    arena.wait(lambda: arena.all_flying(ids), 40.0, "fleet flying again after the restart")
    for name in arena.procs:
        assert arena.alive(name), arena.log(name)


# ------------------------------------------------------------------ the pieces, without processes


def test_fault_table_set_clear_expire_and_link_state():
    from channels import faults

    tab = faults.FaultTable()
    a = faults.make_fault("occlusion", "v03", 1.5, t=100.0)
    b = faults.make_fault("command_loss", "v01", t=100.0)
    c = faults.make_fault("latency", "v01", delay=0.05, jitter=0.01, link="both", t=100.0)
    d = faults.make_fault("mocap_outage", "", 3.0, t=100.0)
    for f in (a, b, c, d):
        tab.apply(f)
    tab.apply(b)  # a repeated event is harmless
    assert len(tab.active()) == 4
    assert tab.any("occlusion", "v03") and not tab.any("occlusion", "v01")
    assert tab.any("mocap_outage", "v07")  # a global fault applies to every vehicle
    assert tab.link_state("v01", "cmd") == dict(down=True, delay=0.05, jitter=0.01, loss=0.0)
    assert tab.link_state("v01", "data") == dict(down=False, delay=0.05, jitter=0.01, loss=0.0)
    assert tab.link_state("v02", "cmd") == dict(down=False, delay=0.0, jitter=0.0, loss=0.0)
    tab.expire(now=101.0)
    assert len(tab.active()) == 4
    tab.expire(now=101.6)  # the occlusion (1.5 s) is over
    assert not tab.any("occlusion", "v03")
    tab.apply(faults.make_clear(kind="command_loss"))
    assert not tab.any("command_loss", "v01") and tab.any("latency", "v01")
    tab.apply(b)  # a cleared fault arriving late does not come back
    assert not tab.any("command_loss", "v01")
    tab.apply(faults.make_clear())
    assert tab.active() == []


@pytest.mark.parametrize(
    "args, match",
    [
        (("teleport", "v01"), "unknown fault kind"),
        (("occlusion", ""), "needs a vehicle id"),
        (("mocap_outage", "v01"), "whole arena"),
        (("occlusion", "v01", -1.0), "duration"),
        (("occlusion", "v/01"), "target"),
        (("latency", "v01"), "latency needs"),
        (("loss", "v01"), "probability"),
    ],
)
def test_bad_faults_refused(args, match):
    from channels import faults

    with pytest.raises(faults.BadFault, match=match):
        faults.make_fault(*args)


def test_fault_events_round_trip_and_garbage_refused():
    from channels import faults

    f = faults.make_fault("loss", "v02", 2.0, loss=0.3, source="dashboard")
    assert faults.decode_event(faults.encode(f)) == f
    c = faults.make_clear("loss", "v02")
    assert faults.decode_event(faults.encode(c)) == c
    for bad in (b"", b"\x00garbage", msgspec.msgpack.encode({"type": "fault", "id": "x"})):
        with pytest.raises(faults.BadFault):
            faults.decode_event(bad)
    assert faults.event_key("fma", f) == "arena/fma/fault/loss/v02"
    assert faults.event_key("fma", faults.make_clear()) == "arena/fma/fault/clear/all"


class _Sink:
    def __init__(self):
        self.got = []

    def put(self, payload):
        self.got.append(payload)


def test_linked_publisher_applies_delay_loss_and_outage():
    from channels.link import LinkedPublisher, reset_link, set_link

    sink = _Sink()
    lp = LinkedPublisher(sink, clock=lambda: 0.0)
    assert lp.put(b"a", 0.0) and sink.got == [b"a"]  # an ideal link sends at once
    set_link(lp.link, delay=0.05)
    lp.put(b"b", 1.0)
    assert lp.pump(1.04) == 0 and lp.in_flight == 1
    assert lp.pump(1.05) == 1 and sink.got[-1] == b"b"
    set_link(lp.link, delay=0.0, down=True)
    assert not lp.put(b"c", 2.0) and sink.got[-1] == b"b"
    reset_link(lp.link)
    set_link(lp.link, loss=0.5)
    kept = sum(lp.put(b"x", 3.0) for _ in range(2000))
    assert 800 < kept < 1200  # the LINK model's own seeded draws
    assert lp.dropped == 2000 - kept + 1
    # cut while in flight: delayed messages are dropped too
    reset_link(lp.link)
    set_link(lp.link, delay=0.1)
    n = len(sink.got)
    lp.put(b"late", 4.0)
    set_link(lp.link, down=True)
    lp.pump(5.0)
    assert len(sink.got) == n


def test_hosted_ids_spawn_pads_and_auto_id():
    from arena.pads import spawn_position
    from channels.identity import auto_id, hosted_ids

    assert hosted_ids("v01", 3) == ["v01", "v02", "v03"]
    assert hosted_ids("v09", 2) == ["v09", "v10"]
    assert hosted_ids("drone7", 2) == ["drone7", "drone8"]
    assert hosted_ids("alpha") == ["alpha"]
    pads = {spawn_position(v) for v in hosted_ids("v01", 32)}
    assert len(pads) == 32
    assert all(abs(x) <= 4.5 and abs(y) <= 4.5 for x, y in pads)
    assert auto_id("zenoh-arena-vehicle-12", resolve=False) == "v12"


@pytest.mark.parametrize(
    "argv",
    [
        ["inject", "occlusion"],
        ["inject", "mocap-outage", "v01"],
        ["inject", "occlusion", "v01", "--for", "0"],
        ["vehicle", "--count", "0"],
        ["vehicle", "--id", "bad/id"],
        ["vehicle", "--connect", "localhost:7447"],
        ["offboard", "--height", "50"],
        ["up", "--vehicles", "-1"],
    ],
)
def test_cli_refuses_bad_arguments_in_one_line(argv):
    out = subprocess.run(
        [*ARENA, *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr


def _pids_mentioning(text: str) -> list[int]:
    import os

    pids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as f:
                if text.encode() in f.read():
                    pids.append(int(d))
        except OSError:
            pass
    return pids


def _listening(port: int) -> bool:
    import socket

    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


@pytest.mark.live
def test_arena_up_supervises_and_stops_everything(tmp_path, compiled):
    import os

    a = LiveArena(tmp_path)
    log = open(tmp_path / "up.log", "wb")
    up = subprocess.Popen(
        [*ARENA, "up", "--vehicles", "2", "--router-port", str(a.port),
         "--mission", "hover", "--no-dashboard"],
        cwd=ROOT, env=a.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    log.close()
    ep = f"127.0.0.1:{a.port}"

    def up_log() -> str:
        return (tmp_path / "up.log").read_text(errors="replace")

    def started() -> bool:
        assert up.poll() is None, f"`arena up` exited {up.returncode}\n{up_log()}"
        # router, mocap, ground station and the two vehicles, and the router accepts
        return len(_pids_mentioning(ep)) >= 5 and _listening(a.port)

    try:
        wait_for(started, 30.0, "the children of `arena up`, the router listening", 0.1, up_log)
        a.observe()
        a.wait(lambda: a.all_flying(["v01", "v02"]), TAKEOFF, "fleet of `arena up` flying")
        # a crashed child is reported, not ignored
        victim = next(
            p for p in _pids_mentioning(ep) if b"v02" in open(f"/proc/{p}/cmdline", "rb").read()
        )
        os.kill(victim, signal.SIGKILL)
        a.wait(lambda: b"v02" in (tmp_path / "up.log").read_bytes()
               and b"killed by signal 9" in (tmp_path / "up.log").read_bytes(), 10.0,
               "the launcher reports the crash")  # fmt: skip
        assert a.tel["v01"].phase == "offboard"
        a.session.close()
        a.session = None
        os.kill(up.pid, signal.SIGINT)
        assert up.wait(30) == 0, (tmp_path / "up.log").read_text()
        wait_for(
            lambda: _pids_mentioning(ep) == [],
            5.0,
            "every child of `arena up` gone (no orphans left behind)",
            details=lambda: _pids_mentioning(ep),
        )
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
            up.wait(10)
        for p in _pids_mentioning(ep):
            try:
                os.killpg(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
        a.close()


def test_up_plan_children_are_real_subcommands():
    from arena.cli import build_parser
    from arena.launcher import ARENA, plan

    kids = plan(7, 7999, per_process=3, dashboard=False)
    names = [c.name for c in kids]
    assert names[:3] == ["router", "mocap", "offboard"]
    assert names[3:] == ["vehicle v01+2", "vehicle v04+2", "vehicle v07"]
    parser = build_parser()
    for c in kids:
        assert c.argv[: len(ARENA)] == ARENA
        args = parser.parse_args(c.argv[len(ARENA) :])
        assert callable(args.func)


def test_ground_stage_machine_takeoff_mission_data_loss_landing():
    """The ground station's stages on synthetic frames and telemetry (no processes, no clock)."""
    import numpy as np

    from arena import ground

    g = ground.Ground(ground.MissionSpec(kind="hover", height=1.0))
    tr = g.add("v01", 0.0)
    assert tuple(g.gs["home"][tr.index]) == (-3.0, -3.0) and g.stage("v01") == "wait"
    frames, upd, due = np.zeros((1, 9)), np.zeros((1, 10)), np.zeros(1, dtype=np.bool_)
    state = {"t": 0.0, "z": 0.0, "goal": 0.0}

    def run(seconds, phase=None, reason="none"):
        cmds = []
        end = state["t"] + seconds
        while state["t"] < end:
            t = state["t"]
            # it climbs and sinks at 0.5 m/s towards its goal height: a teleport would read as a
            # vehicle racing out of control
            step = state["goal"] - state["z"]
            state["z"] += max(-0.0025, min(0.0025, step))
            frames[0] = (tr.index, t, -3.0, -3.0, state["z"], 1.0, 0.0, 0.0, 0.0)
            g.ingest(frames, 1, t, upd, due)
            if phase is not None:
                g.heard("v01", phase, reason, t, owner=g.owner)
            g.update_stages(t)
            cmds += [c.copy() for _, c in g.step_commands(t)]
            state["t"] += 0.005
        return cmds

    assert run(0.5, "idle", "calibrating") == []  # no command while it calibrates
    assert g.stage("v01") == "wait"
    cmds = run(0.2, "idle")
    assert g.stage("v01") == "takeoff" and cmds and all(c[4] == 1.0 for c in cmds)
    state["goal"] = 1.0
    run(2.0, "offboard")
    assert g.stage("v01") == "mission"
    assert tuple(g.mission["p0"][tr.index]) == (-3.0, -3.0, 1.0)
    run(1.2)  # telemetry stops: the data channel is lost
    assert g.stage("v01") == "landing"
    assert g.mission["v"][tr.index][2] < 0.0  # a normal descent, commands still flowing
    state["goal"] = 0.0
    cmds = run(2.3)
    assert g.stage("v01") == "landed" and cmds[-1][0] == 0.0  # motors to idle on the floor
    run(0.5)
    assert g.stage("v01") == "grounded" and run(0.5) == []  # no more commands: it idles
    run(1.2, "idle")  # data channel back, the vehicle idles on the floor
    assert g.stage("v01") == "takeoff"
