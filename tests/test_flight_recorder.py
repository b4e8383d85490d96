"""The flight recorder (docs/live.md#the-flight-recorder): the MCAP format, `arena record` beside
a live fleet (Ctrl-C and SIGKILL), `arena campaign run --record`, and `arena replay`."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import time

import jsonschema
import msgspec
import pytest
from live_helpers import ROOT, ArenaUp, Viewer, free_port, wait_for
from mcap.reader import make_reader

from arena.launcher import ARENA
from channels import faults
from channels import flight_log as fl
from channels import messages as msg

TEL = msg.Telemetry(
    seq=3, id="v01", t=1.5, phase="offboard", reason="none", x=0.1, y=-0.2, z=1.0, vx=0.0,
    vy=0.0, vz=0.0, phi=0.0, theta=0.01, psi=0.0, cmd_age=math.inf, update_age=0.02,
    mocap_ok=True, rejected_cmd=0, rejected_update=0, rejected_decode=0, stale_cmd=0, steps=800,
    late_steps=1, transitions=[msg.Transition(t=1.0, src="idle", dst="offboard", reason="none")],
)  # fmt: skip
SAMPLES = [
    TEL,
    msg.Command(seq=1, c=9.81, p=0.0, q=0.1, r=0.0, mocap_ok=True, sent_ns=123),
    msg.StateUpdate(seq=2, x=0, y=0, z=1, vx=0, vy=0, vz=0, phi=0, theta=0, psi=0),
    msg.TruthBatch(seq=1, t=0.5, ids=["v01"], rows=[(0, 0, 1, 1, 0, 0, 0, 0, 0, 0)]),
    msg.MocapBatch(t=0.5, ids=["v01"], seqs=[4], rows=[(0, 0, 1, 1, 0, 0, 0)], ts=[0.49]),
    faults.Fault(id="f1", kind="occlusion", target="v01", duration=math.inf, t=12.0),
    fl.Liveliness("arena/fma/alive/vehicle/v01", True),
    fl.Estimate(0.1, 0, 0, 1, 0, 0, 0, 0, 0, 0, "emergency_hover"),
]
# as they arrive off the wire: every number in its declared type
SAMPLES = [msgspec.convert(msgspec.to_builtins(m), type(m)) for m in SAMPLES]


def _same(a, b) -> bool:
    return msgspec.msgpack.encode(a) == msgspec.msgpack.encode(b)  # NaN equals itself here


def _read_all(path, tolerant=False):
    return [(t, s, ns, fl.decode(s, d), d) for t, s, ns, d in fl.read(path, tolerant)]


def test_every_message_decodes_back_and_its_schema_validates(tmp_path):
    p = tmp_path / "x.mcap"
    log = fl.FlightLog(p)
    for i, m in enumerate(SAMPLES):
        log.write(f"arena/fma/topic{i}", m, i * 1000)
    log.write_pose("arena/fma/vehicle/v01/pose", 5, 0, 0, 1, 1, 0, 0, 0)
    log.close()
    out = _read_all(p)
    assert len(out) == len(SAMPLES) + 1
    for (_, schema, _, back, data), m in zip(out, SAMPLES, strict=False):
        assert _same(back, m), schema
        jsonschema.validate(json.loads(data), fl.json_schema(type(m)))
    _, schema, _, pose, data = out[-1]
    assert schema == "foxglove.PoseInFrame" and pose["pose"]["position"]["z"] == 1.0
    jsonschema.validate(json.loads(data), fl.POSE_SCHEMA)
    with open(p, "rb") as f:  # mcap's own reader, with the summary and the channels
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == len(SAMPLES) + 1


def test_a_file_cut_short_is_read_up_to_its_last_flushed_chunk(tmp_path):
    p = tmp_path / "x.mcap"
    log = fl.FlightLog(p, flush_every=math.inf)
    for i in range(200):
        log.write("arena/fma/vehicle/v01/telemetry", TEL, i)
    log.tick(force=True)  # a chunk closed, as every second
    for i in range(200, 300):
        log.write("arena/fma/vehicle/v01/telemetry", TEL, i)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(p.read_bytes())  # as a SIGKILL would leave it
    log.close()
    assert len(list(fl.read(cut, tolerant=True))) == 200
    with pytest.raises(fl.FlightLogError):
        list(fl.read(cut))
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"PK\x03\x04 not a recording" * 8)
    with pytest.raises(fl.FlightLogError, match="not"):
        list(fl.read(foreign, tolerant=True))


# ------------------------------------------------------------------------- campaign --record

TINY = """
name = "rec test"
seed = 4
trials = 2
duration = 5.0
height = 1.0
[vehicle]
rotor_drag = 0.4467
[[case]]
name = "1 m/s"
initial_speed = 1.0
fault = { kind = "mocap_outage", trigger = "x_crosses", at = 0.0 }
"""


def test_a_recorded_campaign_names_each_trial_in_trials_mcap(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(TINY)
    out = tmp_path / "o"
    argv = [*ARENA, "campaign", "run", str(f), "--out", str(out), "--quiet", "--record"]
    assert subprocess.run(argv, cwd=ROOT, timeout=300).returncode == 0
    with open(out / "trials.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["recording"] for r in rows] == ["arena/rec_test-00000", "arena/rec_test-00001"]
    by_topic: dict[str, list] = {}
    for topic, _schema, ns, m, _ in _read_all(out / "trials.mcap"):
        by_topic.setdefault(topic, []).append((ns, m))
    for r in rows:
        base = f"{r['recording']}/vehicle/v01"
        truth = by_topic[f"{base}/truth"]
        assert len(truth) == len(by_topic[f"{base}/estimate"]) == len(by_topic[f"{base}/pose"])
        dt = (truth[1][0] - truth[0][0]) / 1e9
        assert dt == pytest.approx(1 / 200)  # 200 Hz, on the simulated clock
        phases = [m.dst for _, m in by_topic[f"{base}/transition"]]
        assert phases[:2] == ["emergency_hover", "crash_landing"]
        onset = by_topic[f"{r['recording']}/fault/mocap_outage/v01"][0][1]
        assert onset.t == pytest.approx(float(r["t_onset"]))
        # the recording is the run: the truth at the onset is where trials.csv says it was
        t_on = float(r["t_onset"])
        x_on = min(truth, key=lambda s: abs(s[1].t - t_on))[1].x
        assert abs(x_on) < 0.02  # the fault's line is x = 0


@pytest.mark.live
def test_a_live_campaign_records_its_arena_and_marks_each_trial(tmp_path):
    """`--backend zenoh --record`: trials.mcap is the campaign's arena as `arena record` records
    it; each row names its vehicle and its flight's span, and `--trial N` selects that flight."""
    from arena.replay import Replay

    f = tmp_path / "c.toml"
    f.write_text(TINY)
    out = tmp_path / "o"
    argv = [*ARENA, "campaign", "run", str(f), "--out", str(out), "--quiet", "--record",
            "--backend", "zenoh"]  # fmt: skip
    p = subprocess.run(argv, cwd=ROOT, timeout=600, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    with open(out / "trials.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    spans = {}
    for i, r in enumerate(rows):
        where, _, span = r["recording"].partition("@")
        assert where.startswith("arena/campaign-") and "/vehicle/c" in where, r["recording"]
        a, b = (float(x) for x in span.split(".."))
        assert 0.0 <= a < b
        spans[i] = (where, a, b)
    assert len({w for w, _, _ in spans.values()}) == len(rows)  # one vehicle per trial
    by_topic: dict[str, list] = {}
    for topic, _schema, ns, m, _ in _read_all(out / "trials.mcap"):
        by_topic.setdefault(topic, []).append((ns, m))
    start = min(ns for msgs in by_topic.values() for ns, _ in msgs)
    for i, (where, a, b) in spans.items():
        # the vehicle's telemetry lies in its flight, and shows its fail-safe after the fault
        tel = [(ns, m) for ns, m in by_topic[f"{where}/telemetry"] if a <= (ns - start) / 1e9 <= b]
        assert len(tel) > 30 * (b - a) * 0.8, (where, len(tel), b - a)
        phases = {m.phase for _, m in tel}
        assert {"offboard", "emergency_hover"} <= phases, phases
        assert by_topic[f"{where}/cmd"] and by_topic[f"{where}/update"]
        arena_root = where.rsplit("/vehicle/", 1)[0]
        marks = [m for _, m in by_topic[f"{arena_root}/trial"] if m.index == i]
        assert len(marks) == 1 and marks[0].vehicle == where.rsplit("/", 1)[1]
        # a replay of row i is that flight
        rp = Replay(None, str(out / "trials.mcap"), None, i)
        try:
            t0, duration = rp.span()
            assert duration == pytest.approx(b - a, abs=1e-3)
            assert (t0 - start) / 1e9 == pytest.approx(a, abs=1e-3)
            n = sum(
                1 for _, topic, _ in rp.messages(0.0, duration) if topic == f"{where}/telemetry"
            )
            assert n == len(tel)
        finally:
            rp.close()


# ------------------------------------------------------------------------------ live arena


def _run(argv, env, **kw):
    return subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, **kw)


@pytest.mark.live
def test_record_kill_replay(tmp_path):
    up = ArenaUp(2, "--no-dashboard", "--record", str(tmp_path / "rec"), state=tmp_path / "st")
    try:
        up.wait_flying()
        env = up.env
        # 1. a standalone recording of 4 s, finished on its own
        a = tmp_path / "a.mcap"
        done = _run(up.tool("record", "--out", str(a), "--duration", "4"), env, timeout=60)
        assert done.returncode == 0, done.stderr
        assert "0 lost" in done.stderr and "telemetry" in done.stderr
        tel = [m for t, _, _, m, _ in _read_all(a) if t == "arena/fma/vehicle/v01/telemetry"]
        assert len(tel) > 60  # 30 Hz for 4 s
        assert all(b.seq == a_.seq + 1 for a_, b in zip(tel, tel[1:], strict=False))  # no gap
        # 2. SIGKILL: what it wrote until about a second before is there
        k = tmp_path / "k.mcap"
        rec = subprocess.Popen(up.tool("record", "--out", str(k)), cwd=ROOT, env=env,
                               stderr=subprocess.DEVNULL)  # fmt: skip
        wait_for(lambda: k.exists() and k.stat().st_size > 20_000, 30, "k.mcap being written")
        time.sleep(2.5)  # let it record: the kill must land mid-chunk
        t_kill = time.time_ns()
        rec.send_signal(signal.SIGKILL)
        rec.wait(10)
        got = list(fl.read(k, tolerant=True))
        assert got and max(ns for _, _, ns, _ in got) > t_kill - 2.5e9
        # 3. the 4 s recording replayed while a third recorder watches the replay arena
        r = tmp_path / "r.mcap"
        watch = subprocess.Popen(
            up.tool("record", "--arena", "replay-fma", "--out", str(r), "--duration", "9"),
            cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        time.sleep(1.0)  # the watcher's subscriptions reach the router
        rep = _run(up.tool("replay", str(a)), env, timeout=60)
        assert rep.returncode == 0, rep.stderr
        watch.wait(30)
        again = [
            m for t, _, _, m, _ in _read_all(r) if t == "arena/replay-fma/vehicle/v01/telemetry"
        ]
        assert [m.seq for m in again] == [m.seq for m in tel]  # every one, in order
        assert all(_same(x, y) for x, y in zip(again, tel, strict=True))
    finally:
        up.stop()
    # 4. arena up's own recorder finished its file on Ctrl-C: summary, index, every channel
    (full,) = list((tmp_path / "rec").glob("*.mcap"))
    with open(full, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    assert {"arena/fma/batch/v01/cmd", "arena/fma/vehicle/v02/pose"} <= topics
    assert "arena/fma/vehicle/v02/telemetry" in topics  # the batches' rows, per vehicle
    assert summary.statistics.message_count > 1000


def test_replay_refuses_a_foreign_or_cut_file_in_one_line(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap at all" * 10)
    cut = tmp_path / "cut.mcap"
    log = fl.FlightLog(tmp_path / "whole.mcap")
    log.write("arena/fma/vehicle/v01/telemetry", TEL, 1)
    log.tick(force=True)
    cut.write_bytes((tmp_path / "whole.mcap").read_bytes())
    log.close()
    env = {**os.environ}
    for f, what in ((bad, "not an MCAP recording"), (cut, "cut short")):
        done = _run([*ARENA, "replay", str(f), "--insecure"], env, timeout=30)
        assert done.returncode == 2
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and what in lines[0], done.stderr


def _synthetic(path, seconds: float = 30.0, rate: float = 30.0):
    """A recording of v01's telemetry only: ``seconds`` of it at ``rate`` Hz, t = seq / rate."""
    log = fl.FlightLog(path)
    t0 = 1_700_000_000 * 10**9
    log.write("arena/fma/liveliness", fl.Liveliness("arena/fma/alive/vehicle/v01", True), t0)
    for k in range(int(seconds * rate)):
        m = msgspec.structs.replace(TEL, seq=k, t=k / rate, cmd_age=0.01)
        log.write("arena/fma/vehicle/v01/telemetry", m, t0 + int(k / rate * 1e9))
    log.close()


@pytest.mark.live
def test_the_replay_bar_controls_pause_seek_and_rate(tmp_path):
    """What the dashboard's replay bar sends (ReplayControl) moves the replay: its state says so
    and its telemetry follows."""
    from live_helpers import LiveArena

    from channels import keys
    from channels import session as zs

    f = tmp_path / "syn.mcap"
    _synthetic(f)
    arena = LiveArena(tmp_path)
    try:
        arena.start_router()
        arena.start(
            "replay", "replay", str(f), "--loop", "--connect", arena.endpoint, connect=False
        )
        s = zs.open_session(connect=[arena.endpoint], credential=arena.credential("operator"))
        states, tels = [], []
        subs = [
            s.declare_subscriber(
                keys.replay("replay-fma", "state"),
                lambda x: states.append(msg.decode(x.payload.to_bytes(), msg.ReplayState)),
            ),
            s.declare_subscriber(
                keys.telemetry("replay-fma", "v01"),
                lambda x: tels.append(msg.decode(x.payload.to_bytes(), msg.Telemetry)),
            ),
        ]

        def send(action, value=0.0):
            s.put(
                keys.replay("replay-fma", "control"), msg.encode(msg.ReplayControl(action, value))
            )

        wait_for(lambda: states and tels, 30, "the replay's state and telemetry" + arena.logs())
        assert states[-1].duration == pytest.approx(30.0 - 1 / 30.0, abs=0.05)
        send("pause")
        wait_for(lambda: states[-1].paused, 10, "paused")
        t_paused, n = states[-1].t, len(tels)
        wait_for(lambda: len(states) > 3 and states[-1].paused, 10, "more states")
        assert states[-1].t == pytest.approx(t_paused, abs=1e-6) and len(tels) <= n + 1
        send("seek", 20.0)
        send("rate", 4.0)
        send("play")
        wait_for(lambda: not states[-1].paused and states[-1].rate == 4.0, 10, "playing at 4x")
        wait_for(lambda: tels and tels[-1].t >= 20.0, 10, "telemetry from 20 s on")
        t1, w1 = states[-1].t, time.monotonic()
        wait_for(lambda: states[-1].t > t1 + 2.0, 10, "4x")
        rate = (states[-1].t - t1) / (time.monotonic() - w1)
        assert 2.5 < rate < 5.0, rate  # about 4 recording seconds per second
        # the dashboard on the replay arena: its replay bar follows the state and its buttons
        # send the controls
        from dashboard.app import Dashboard

        dash = Dashboard(arena.session_as("operator"), "replay-fma", port=free_port()).start()
        viewer = Viewer(dash.port)  # the bar is drawn for a page that watches
        try:
            assert dash.panels.replay_bar is not None
            wait_for(lambda: dash.replay_state is not None, 10, "the dashboard hears the replay")
            wait_for(lambda: dash.panels.replay_time.value > 0.0, 10, "the bar moves")
            assert dash.panels.replay_time.max == pytest.approx(states[-1].duration, abs=0.1)
            dash.replay_control("pause")
            wait_for(lambda: dash.replay_state.paused, 10, "paused from the dashboard")
            wait_for(lambda: "paused" in dash.panels.replay_info.content, 10, "bar says paused")
        finally:
            viewer.close()
            dash.stop()
        for sub in subs:
            sub.undeclare()
        s.close()
    finally:
        arena.close()
