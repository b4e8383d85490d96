"""The live fleet flies a plant error model (`--model`), and a killed vehicle can be powered on.

Real `arena` processes on loopback, a free port per arena, every process group killed at the end
(tests/live_helpers.LiveArena), marked ``live``; the model's parsing and draws without them (fast).
The timeouts only bound how long we wait.
"""

from __future__ import annotations

import math
import subprocess
import time

import numpy as np
import pytest

from arena import cli
from arena.campaign import analytic
from arena.launcher import ARENA, plan
from channels import fault_board
from tests.live_helpers import ROOT, LiveArena
from tests.test_live_fleet import compiled  # noqa: F401 (compile the kernels once, first)
from vehicle import config, errormodel

TAKEOFF = 60.0  # s allowed for start-up (compile/cache load), 2 s calibration and the climb
MODEL = "campaigns/paper_fig5.toml"  # its [vehicle]: Hummingbird drag, hub height, motor lag...
SPEED, RADIUS = 2.0, 1.5  # the circle both vehicles fly, m/s and m
VID = "v11"  # its pad (1, 1) leaves room for the circle (centre 1.5 m in -x of the pad)


@pytest.fixture
def arenas(tmp_path, compiled):  # noqa: F811 (the fixture imported above)
    made: list[LiveArena] = []

    def make(name: str) -> LiveArena:
        d = tmp_path / name
        d.mkdir()
        a = LiveArena(d, arena=name)
        made.append(a)
        return a

    try:
        yield make
    finally:
        for a in made:
            a.close()


# ------------------------------------------------------------------------------ bad --model


def _one_line_exit_2(capsys, argv) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "error" in err, err
    return err


def test_bad_model_exits_2_with_one_line_naming_the_key(tmp_path, capsys):
    bad_file = tmp_path / "bad.toml"
    bad_file.write_text("[vehicle]\nrotor_drag = -1.0\n")
    no_table = tmp_path / "none.toml"
    no_table.write_text("name = 'x'\n")
    for cmd in (["vehicle"], ["offboard"], ["up"]):
        err = _one_line_exit_2(capsys, [*cmd, "--model", "rotor_dragg=0.4"])
        assert "rotor_dragg" in err
        err = _one_line_exit_2(capsys, [*cmd, "--model", MODEL, "--model", "hub_height=7"])
        assert "vehicle.hub_height" in err and "<= 0.5" in err
    assert "vehicle.rotor_drag" in _one_line_exit_2(capsys, ["vehicle", "--model", str(bad_file)])
    assert "no [vehicle] table" in _one_line_exit_2(capsys, ["vehicle", "--model", str(no_table)])
    assert "no such file" in _one_line_exit_2(capsys, ["offboard", "--model", "nope.toml"])
    assert "vehicle.offboard_drag" in _one_line_exit_2(
        capsys, ["offboard", "--model", "offboard_drag=maybe"]
    )
    # and as a process: exit status 2, one line on stderr, before any Zenoh session
    p = subprocess.run(
        [*ARENA, "vehicle", "--model", "gyro_noise=nan", "--connect", "tcp/127.0.0.1:1"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().count("\n") == 0 and "vehicle.gyro_noise" in p.stderr, p.stderr


def test_model_items_file_then_keys_and_per_vehicle_draws():
    """A campaign file gives its [vehicle]; key=value items override it in order. Each vehicle's
    draw depends on (seed, id) only, so packing vehicles into processes changes nothing."""
    from arena.campaign import spec

    v = config.parse([MODEL, "gyro_noise=0", "offboard_drag=[0.3, 0.0]"])
    ref = spec.load(MODEL).vehicle
    assert v.rotor_drag == ref.rotor_drag and v.hub_height == ref.hub_height
    assert v.gyro_noise == 0.0 and v.feedforward() == (0.3, 0.0)
    assert config.parse(config.as_items(ref)) == ref
    a = errormodel.draw_fleet(["v01", "v02", "v03"], ref, seed=7)
    b = errormodel.draw_fleet(["v03"], ref, seed=7)
    assert np.array_equal(a[2].gyro_bias, b[0].gyro_bias)
    assert np.array_equal(a[2].gamma, b[0].gamma)
    assert not np.array_equal(a[0].gamma, a[1].gamma)
    assert not np.array_equal(a[0].gamma, errormodel.draw_fleet(["v01"], ref, seed=8)[0].gamma)
    assert np.all(np.abs(a[0].gyro_bias) < 5 * ref.gyro_bias_sigma)
    assert np.any(a[0].gyro_bias != 0.0)
    # `arena up --model` hands the items to the vehicles (with the seed) and the ground station
    kids = {k.name: k.argv for k in plan(2, 7999, dashboard=False, model=[MODEL], seed=4)}
    for name in ("offboard", "vehicle v01", "vehicle v02"):
        assert kids[name][kids[name].index("--model") + 1] == MODEL, kids[name]
    assert kids["vehicle v02"][kids["vehicle v02"].index("--seed") + 1] == "4"
    parser = cli.build_parser()
    for argv in kids.values():  # real subcommands, options they accept
        assert callable(parser.parse_args(argv[len(ARENA) :]).func)


def test_live_plant_rows_are_the_simulators():
    """A live vehicle handed a trial's model and draws gets the PLANT_PARAMS row the simulator
    builds for that trial, field for field, except the gyro bias, which the vehicle process
    applies once its power-on calibration ends, and the nets, which the live arena always has."""
    from arena.campaign import runner, spec
    from vehicle import host

    c = spec.load(MODEL)
    b, trials = runner.build(c, ideal_too=True)
    for t in (trials[0], trials[-1]):  # a "model" and an "ideal" trial
        v = c.vehicle if t.variant == "model" else config.IDEAL_VEHICLE
        draw = errormodel.ErrorDraw(v, np.asarray(t.gyro_bias), np.asarray(t.gamma))
        _, _, _, pp = host.new_fleet([(0.0, 0.0)], [1], None, [draw])
        sim_row = b.pp[t.index]
        for name in sim_row.dtype.names:
            want = np.zeros(3) if name == "gyro_bias" else sim_row[name]
            if name == "nets":
                want = True  # the simulator's open space (nets = false) is not flown live
            assert np.array_equal(pp[0][name], want), (t.variant, name)
    assert np.any(b.pp[trials[0].index]["gyro_bias"] != 0.0)


# ---------------------------------------------------------------------- the model is flown


def _along_track_tilt(samples) -> np.ndarray:
    """Per truth sample, the tilt of the thrust axis b3 = R e3 towards the horizontal velocity,
    atan2(b3 . v_hat, b3_z): the drag trim pitch when flying at speed (a circle's centripetal
    tilt is perpendicular to the velocity and drops out)."""
    out = []
    for s in samples:
        qw, qx, qy, qz = s.qw, s.qx, s.qy, s.qz
        b3 = (2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy))
        vh = math.hypot(s.vx, s.vy)
        out.append(math.atan2((b3[0] * s.vx + b3[1] * s.vy) / vh, b3[2]))
    return np.array(out)


@pytest.mark.live
def test_vehicle_with_a_model_flies_its_drag_trim_an_ideal_one_flies_level(arenas):
    """Two arenas, one vehicle each, the same circle at 2 m/s: the one started with the paper's
    error model (and a ground station feeding its drag forward) leans into its airspeed by the
    drag trim of arena.campaign.analytic.trim_pitch; the ideal one does not lean at all."""
    model = config.parse([MODEL])
    trim = analytic.trim_pitch(model, SPEED)
    assert math.degrees(trim) > 4.0  # a lean the test can tell from level
    circle = ("--mission", "circle", "--speed", str(SPEED), "--radius", str(RADIUS))
    runs = {}
    for name, extra in (("drag", ("--model", MODEL)), ("ideal", ())):
        a = arenas(name)
        a.start_router()
        a.start("mocap", "mocap")
        a.start("offboard", "offboard", *circle, *extra)
        a.start(VID, "vehicle", "--id", VID, "--seed", "1", *extra)
        a.observe()
        runs[name] = a
    for a in runs.values():
        a.wait(lambda a=a: a.all_flying([VID]), TAKEOFF, f"{VID} flying in {a.arena}")
    # 6 s of the circle, on the vehicle's own clock: the start-up transient (speed 0 -> 2 m/s) dies
    # out; then the truth of 4 s more, most of a lap (4.7 s)
    for a in runs.values():
        a.run_on([VID], 6.0, f"{VID}'s start-up transient in {a.arena}")
    for a in runs.values():
        a.pump()
        a.truth[VID].clear()
    for a in runs.values():
        a.wait(
            lambda a=a: len(a.truth[VID]) > 1 and a.truth[VID][-1].t - a.truth[VID][0].t >= 4.0,
            30.0,
            f"4 s of {VID}'s truth in {a.arena}",
        )
    tilt = {}
    for name, a in runs.items():
        tail = a.truth[VID]
        assert len(tail) > 300, (name, len(tail))
        speeds = np.array([math.hypot(s.vx, s.vy) for s in tail])
        assert abs(speeds.mean() - SPEED) < 0.2, (name, speeds.mean())
        assert a.tel[VID].phase == "offboard", (name, a.tel[VID].phase)
        tilt[name] = float(np.degrees(_along_track_tilt(tail).mean()))
    assert abs(tilt["drag"] - math.degrees(trim)) < 1.0, (tilt, math.degrees(trim))
    assert abs(tilt["ideal"]) < 1.0, tilt


# ------------------------------------------------------------------------ kill, then power on


@pytest.mark.live
def test_killed_vehicle_falls_and_powers_on_again_on_the_floor(arenas):
    """A kill cuts the power: the vehicle leaves liveliness and telemetry, and falls. Cleared (v01,
    explicitly) or expired (v02, --for), it powers on where it fell, on the floor below its hover
    point, calibrates afresh, and the ground station flies it off again; its process lives on
    (v01 is alone in its process)."""
    from arena.commands import fleet_status

    a = arenas("kill")
    ids = a.start_fleet(3, "hover")
    a.wait(lambda: a.all_flying(ids), TAKEOFF, f"{ids} flying")
    a.run_on(ids, 1.0, "1 s of hover before the kill")
    where = {v: (a.truth[v][-1].x, a.truth[v][-1].y) for v in ids}
    f1 = fault_board.inject(a.session, a.arena, "kill", "v01", source="test")
    fault_board.inject(a.session, a.arena, "kill", "v02", 3.0, source="test")
    t_kill = time.monotonic()

    def listed() -> set[str]:
        return {r["id"] for r in fleet_status(a.session, a.arena, listen_s=0.0)}

    a.wait(lambda: not {"v01", "v02"} & listed(), 5.0, "v01, v02 gone from liveliness")
    # what they sent before the kill is delivered while v03 flies 0.5 s on; then, powered off,
    # they stay silent while v03 flies 1 s more
    a.run_on(["v03"], 0.5, "v03 flying on while the killed vehicles' last samples arrive")
    n_truth = {v: len(a.truth[v]) for v in ("v01", "v02")}
    n_tel = {v: len(a.tel_history[v]) for v in ("v01", "v02")}
    a.holds(
        lambda: all(
            len(a.truth[v]) == n_truth[v] and len(a.tel_history[v]) == n_tel[v]
            for v in ("v01", "v02")
        ),
        ["v03"],
        1.0,
        "v01 and v02 powered off: silent",
    )
    assert a.alive("v01"), a.log("v01")
    fault_board.clear(a.session, a.arena, fault_id=f1.id, source="test")
    a.wait(lambda: {"v01", "v02"} <= listed(), 10.0, "v01, v02 back in liveliness")
    assert time.monotonic() - t_kill > 2.5  # v02's kill held its 3 s
    for v in ("v01", "v02"):
        a.wait(
            lambda v=v: len(a.tel_history[v]) > n_tel[v] and len(a.truth[v]) > n_truth[v],
            5.0,
            f"{v} telemetry and truth again",
        )
        first = a.tel_history[v][n_tel[v]]
        assert first.phase == "idle" and first.reason == "calibrating", first
        assert len(first.transitions) == 0  # fresh firmware: an empty transition log
        back = a.truth[v][n_truth[v]]
        assert back.z == 0.0 and back.vx == back.vy == back.vz == 0.0, back
        assert math.hypot(back.x - where[v][0], back.y - where[v][1]) < 0.2, (back, where[v])
        assert abs(back.qx) < 1e-9 and abs(back.qy) < 1e-9, back  # level on its legs
    # after the 2 s calibration the ground station takes both off again; v03 flew throughout
    a.wait(lambda: a.all_flying(ids), TAKEOFF, "v01, v02 flying again")
    v03 = a.tel["v03"].transitions
    assert not any(tr.dst == "emergency_hover" for tr in v03), (
        v03,
        a.log("v03"),
        a.log("offboard"),
    )
    for name in a.procs:
        assert a.alive(name), a.log(name)
