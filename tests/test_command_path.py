"""The command path of a live vehicle process: accepted on arrival, used by the next step, both
latencies reported in telemetry.

A real router and one `arena vehicle` process on a loopback port of their own; the test sends the
commands itself (marked ``live``). The ground station's command schedule, without processes, is
fast.
"""

from __future__ import annotations

import math
import time

import pytest
from live_helpers import LiveArena

from channels import keys
from channels import messages as msg
from channels import session as zs

ARENA = "cmdpath"


@pytest.fixture
def vehicle(tmp_path):
    a = LiveArena(tmp_path, arena=ARENA)
    try:
        a.start_router()
        a.start("v01", "vehicle", "--id", "v01")
        a.observe(truth=False)
        # powered on: 2 s of gyro calibration on the floor, commands held meanwhile
        a.wait(lambda: "v01" in a.tel and a.tel["v01"].reason != "calibrating", 30.0, "calibrated")
        yield a
    finally:
        a.close()


def _send(pub, seq: int, lease: int) -> None:
    cmd = msg.Command(
        seq=seq, c=0.0, p=0.0, q=0.0, r=0.0, mocap_ok=True, sent_ns=time.time_ns(), lease=lease
    )
    pub.put(msg.encode(cmd))


@pytest.mark.live
def test_one_command_accepted_then_used_both_latencies_reported(vehicle) -> None:
    """One command, nothing after it: telemetry then reports that command's two latencies, and
    being stamped on one clock, accepted (on arrival) can come no later than used (the end of
    the first step after it). A stale repeat is counted and changes neither."""
    a = vehicle
    tel0 = a.tel["v01"]
    assert math.isinf(tel0.cmd_accept_ms) and math.isnan(tel0.cmd_latency_ms)  # none yet
    lease = a.take_lease("v01")  # the test is the vehicle's ground station
    pub = zs.command_publisher(a.writer(keys.cmd(ARENA, "v01")), keys.cmd(ARENA, "v01"))
    assert zs.wait_matching(pub, 10.0)
    seq = 1
    _send(pub, seq, lease)
    a.wait(lambda: math.isfinite(a.tel["v01"].cmd_latency_ms), 10.0, "the command's latencies")
    t = a.tel["v01"]
    assert 0.0 < t.cmd_accept_ms <= t.cmd_latency_ms, (t.cmd_accept_ms, t.cmd_latency_ms)
    assert t.stale_cmd == 0 and t.rejected_cmd == 0
    first = (t.cmd_accept_ms, t.cmd_latency_ms)

    _send(pub, seq, lease)  # a replay: ignored and counted, the latencies stay those of seq
    a.wait(lambda: a.tel["v01"].stale_cmd == 1, 10.0, "the replay counted")
    t = a.tel["v01"]
    assert (t.cmd_accept_ms, t.cmd_latency_ms) == first
    pub.undeclare()
    assert a.alive("v01"), a.log("v01")


@pytest.mark.live
def test_garbage_on_the_command_key_is_counted_in_the_callback(vehicle) -> None:
    a = vehicle
    pub = a.writer(keys.cmd(ARENA, "v01")).declare_publisher(keys.cmd(ARENA, "v01"))
    assert zs.wait_matching(pub, 10.0)
    for payload in (b"", b"\xc1", b"not msgpack"):
        pub.put(payload)
    a.wait(lambda: a.tel["v01"].rejected_decode == 3, 10.0, "three rejected payloads")
    assert a.alive("v01"), a.log("v01")


def test_commands_of_vehicles_taking_off_together_are_spread_over_the_ticks() -> None:
    """50 vehicles that take off in the same stage-machine tick: each still gets a command every
    1/60 s, the first within one period, but on its own phase, so the ground station's 2 ms
    ticks carry a few commands each rather than all 50 in one burst."""
    from arena.ground import Ground, MissionSpec

    g = Ground(MissionSpec(), capacity=64)
    t0 = 10.0
    tracks = [g.add(f"v{i + 1:02d}", t0) for i in range(50)]
    for tr in tracks:
        g.heard(tr.vid, "idle", "none", t0, owner=g.owner)  # ours
        g.take_off(tr, t0)
    per_tick, first, count = [], {}, {tr.vid: 0 for tr in tracks}
    for k in range(500):  # 1 s of 2 ms ticks
        t = t0 + 0.002 * k
        out = g.step_commands(t)
        per_tick.append(len(out))
        for tr, _ in out:
            first.setdefault(tr.vid, t)
            count[tr.vid] += 1
    period = float(g.op["period"][0])
    assert all(59 <= c <= 61 for c in count.values()), count
    assert max(first.values()) - t0 <= period + 0.002
    assert max(per_tick) <= 10, max(per_tick)  # 50 / 8.3 ticks per period = 6 on average


def test_a_ground_station_stall_keeps_each_vehicle_on_its_own_phase() -> None:
    """After a 100 ms stall, one catch-up command goes out at once, and the commands then return
    to the vehicle's own slot of the period: a stall must not line the vehicles up again."""
    from arena.ground import Ground, MissionSpec

    g = Ground(MissionSpec(), capacity=8)
    t0 = 10.0
    tracks = [g.add(f"v{i + 1:02d}", t0) for i in range(2)]
    for tr in tracks:
        g.heard(tr.vid, "idle", "none", t0, owner=g.owner)  # ours
        g.take_off(tr, t0)
    period = float(g.op["period"][0])
    sent: dict[str, list[float]] = {tr.vid: [] for tr in tracks}

    def run(t_from: float, t_to: float) -> None:
        for k in range(int(round((t_to - t_from) / 0.002))):
            t = t_from + 0.002 * k
            for tr, _ in g.step_commands(t):
                sent[tr.vid].append(t)

    run(t0, t0 + 0.5)
    phase = {v: ts[-1] % period for v, ts in sent.items()}
    assert abs(phase["v01"] - phase["v02"]) > 0.002  # on different ticks before the stall
    n_before = {v: len(ts) for v, ts in sent.items()}
    run(t0 + 0.6, t0 + 1.2)  # the ground station stalled for 100 ms
    for v, ts in sent.items():
        after = ts[n_before[v] :]
        assert after[0] == pytest.approx(t0 + 0.6)  # the catch-up command
        assert after[1] - after[0] > period / 2  # one catch-up only
        for t in after[1:]:  # then its own slot again, to the 2 ms tick
            d = (t % period - phase[v] + period / 2) % period - period / 2
            assert abs(d) <= 0.0021, (v, t, d)
