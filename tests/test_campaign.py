"""Campaigns: the file schema and its errors, determinism, outputs, atomic writes, outcomes, and the
analytic prediction of eq (25)."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from arena import cli
from arena.atomic import atomic_path, atomic_write
from arena.campaign import analytic, command, metrics, runner, spec

ROOT = Path(__file__).resolve().parents[1]
CAMPAIGNS = ROOT / "campaigns"

SMALL = """
name = "small"
seed = 11
trials = 2
duration = 3.0
[vehicle]
gyro_bias_sigma = 0.005
thrust_factor_sigma = 0.01
rotor_drag = 0.4467
frame_drag_xy = 0.01
inflow_gain = 0.0888
motor_tau = 0.005
gyro_noise = 0.00087
mocap_pos_noise = 0.0001
mocap_att_noise_deg = 0.1
[[case]]
name = "hover"
initial_speed = 0.0
fault = { kind = "mocap_outage", trigger = "x_crosses", at = 0.0 }
[[case]]
name = "2 m/s"
initial_speed = 2.0
fault = { kind = "mocap_outage" }
"""


def _run_cli(args: list[str]) -> int:
    return cli.main(["campaign", "run", *args])


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> tuple[Path, Path]:
    """(campaign file, output dir) of one CLI run of the small campaign."""
    d = tmp_path_factory.mktemp("small")
    f = d / "small.toml"
    f.write_text(SMALL)
    out = d / "out"
    assert _run_cli([str(f), "--out", str(out), "--quiet"]) == 0
    return f, out


# ---------------------------------------------------------------------------------- determinism


def test_same_seed_gives_byte_identical_outputs(small, tmp_path):
    f, out = small
    again = tmp_path / "again"
    assert _run_cli([str(f), "--out", str(again), "--quiet"]) == 0
    assert (again / "trials.csv").read_bytes() == (out / "trials.csv").read_bytes()
    assert (again / "summary.json").read_bytes() == (out / "summary.json").read_bytes()
    other = tmp_path / "other"
    assert _run_cli([str(f), "--out", str(other), "--quiet", "--seed", "12"]) == 0
    assert (other / "trials.csv").read_bytes() != (out / "trials.csv").read_bytes()


def test_chunking_does_not_change_the_result():
    c = spec.decode(SMALL)
    a, _ = runner.build(c)
    b, _ = runner.build(c)
    ra = runner.simulate(a, c.duration, chunk=0.1)
    rb = runner.simulate(b, c.duration, chunk=c.duration)
    assert a.sim.tobytes() == b.sim.tobytes()
    assert a.ps.tobytes() == b.ps.tobytes()
    np.testing.assert_array_equal(ra, rb)


def test_trial_seeds_depend_only_on_campaign_seed_case_and_trial():
    c = spec.decode(SMALL)
    more = msgspec.structs.replace(
        c, case=[msgspec.structs.replace(c.case[0], trials=5), c.case[1]]
    )
    seeds = {(t.case_index, t.trial): t.seed for t in runner.trials_of(c)}
    seeds_more = {(t.case_index, t.trial): t.seed for t in runner.trials_of(more)}
    assert seeds[(1, 0)] == seeds_more[(1, 0)] and seeds[(1, 1)] == seeds_more[(1, 1)]
    assert len(set(seeds_more.values())) == len(seeds_more)
    # the residual errors are drawn from the trial seed, and scale with the sigmas
    t = runner.trials_of(c)[0]
    assert np.std(t.gamma) > 0 and max(abs(x) for x in t.gyro_bias) < 5 * 0.005


# -------------------------------------------------------------------------------------- outputs


def test_outputs_exist_with_the_documented_columns(small):
    _, out = small
    for name in command.OUTPUTS:
        assert (out / name).stat().st_size > 0, name
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary left
    with open(out / "trials.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0].keys()) == metrics.NAMES
    assert len(rows) == 4  # 2 cases x 2 trials
    assert {r["case"] for r in rows} == {"hover", "2 m/s"}
    for r in rows:
        assert r["outcome"] in metrics.OUTCOMES
        float(r["speed_after_hover"])  # every numeric cell parses (nan included)

    def no_nan(token):
        raise AssertionError(f"summary.json holds {token}")

    s = json.loads((out / "summary.json").read_text(), parse_constant=no_nan)
    assert [k["name"] for k in s["cases"]] == ["hover", "2 m/s"]
    for k in s["cases"]:
        assert k["count"] == 2 and sum(k["outcomes"].values()) == 2
        assert set(k["mean"]) == set(metrics.STAT_COLUMNS) == set(k["std"])
        assert k["analytic"]["speed_after_hover"] >= 0
    assert s["cases"][0]["mean"]["ke_reduction"] is None  # from hover: undefined -> null
    assert s["cases"][0]["paper"]["speed_after_hover"] == 0.3
    assert (out / "fig5.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| hover | 0 | 0.3 |" in (out / "comparison.md").read_text()


def test_hover_case_faults_at_lead_time_and_moving_cases_at_x0():
    c = spec.decode(SMALL)
    r = runner.run(c)
    for t in r.trials:
        s = r.batch.sim[t.index]
        if t.initial_speed == 0.0:
            assert s["t_onset"] == pytest.approx(c.lead_time, abs=1e-9)
        else:
            assert s["t_onset"] == pytest.approx(c.lead_time, abs=0.02)
            assert abs(s["onset_pos"][0]) < 0.02


def test_trials_start_in_steady_flight_with_the_full_error_model():
    """sim.prepare puts each vehicle where a long flight would have it, so the fault meets steady
    flight, not a start transient: with the paper campaign's error model (drag at the hubs,
    thrust-factor errors, residual bias, noise), from hover to 8 m/s, the pitch stays within
    0.5 deg of its trim and |v_z| under 0.5 cm/s until the fault. (Before the rate-estimate
    offset, the hub moment and the mocap lag were settled, the 8 m/s vehicles swung 2.7 deg and
    sank at 4.7 cm/s; with noise alone the hover wobbles ~0.15 deg.)"""
    from arena import sim
    from vehicle.rotation import quat_to_euler

    c = spec.load(CAMPAIGNS / "paper_fig5.toml")
    b, trials = runner.build(msgspec.structs.replace(c, ideal_too=False, trials=3))
    dt = float(b.fp["dt"][0])
    pitch0 = np.array([quat_to_euler(*q)[1] for q in b.ps["quat"]])
    worst_pitch = worst_vz = 0.0
    for k in range(1, 37):  # 0.45 s in 12.5 ms chunks, before the first onset (~0.49 s)
        sim.advance(b, int(round(k * 0.0125 / dt)))
        assert np.all(np.isnan(b.sim["t_onset"]))
        pitch = np.array([quat_to_euler(*q)[1] for q in b.ps["quat"]])
        worst_pitch = max(worst_pitch, float(np.abs(pitch - pitch0).max()))
        worst_vz = max(worst_vz, float(np.abs(b.ps["vel"][:, 2]).max()))
    assert math.degrees(worst_pitch) < 0.5
    assert worst_vz < 0.005


def test_progress_bar_reaches_100_percent():
    buf = io.StringIO()
    bar = command.ProgressBar("x", 8.0, stream=buf)
    bar(0.5)
    bar(1.0)
    bar.close()
    assert "100%" in buf.getvalue() and buf.getvalue().endswith("\n")


# ------------------------------------------------------------------------------------ bad input

BAD = [
    ("unknown key", SMALL.replace("[vehicle]\n", "[vehicle]\ncolour = 1\n"),
     ["colour", "$.vehicle"]),
    ("unknown top key", "bogus = 1\n" + SMALL, ["bogus", "`$`"]),
    ("bad kind", SMALL.replace('kind = "mocap_outage" }', 'kind = "meteor" }'),
     ["meteor", "$.case[1].fault.kind"]),
    ("negative trials", SMALL.replace("trials = 2", "trials = -1"), ["$.trials"]),
    ("zero case trials", SMALL.replace('initial_speed = 2.0', 'initial_speed = 2.0\ntrials = 0'),
     ["$.case[1].trials"]),
    ("nan", SMALL.replace("rotor_drag = 0.4467", "rotor_drag = nan"), ["$.vehicle.rotor_drag"]),
    ("duplicate", SMALL.replace('"2 m/s"', '"hover"'), ["duplicate", "$.case[1].name"]),
    ("malformed", SMALL.replace("[vehicle]", "[vehicle"), ["malformed TOML", "line"]),
]  # fmt: skip


@pytest.mark.parametrize("label, text, needles", BAD, ids=[b[0] for b in BAD])
def test_bad_campaign_files_fail_with_one_line(tmp_path, capsys, label, text, needles):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    out = tmp_path / "out"
    assert _run_cli([str(f), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert str(f) in err
    for needle in needles:
        assert needle in err, (needle, err)
    assert not out.exists()  # nothing written for a bad file


def test_missing_file_and_bad_arguments(tmp_path, capsys):
    assert _run_cli([str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nope.toml" in err and "no such" in err
    f = tmp_path / "small.toml"
    f.write_text(SMALL)
    (tmp_path / "afile").write_text("")
    assert _run_cli([str(f), "--out", str(tmp_path / "afile")]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert _run_cli([str(f), "--out", str(tmp_path / "o"), "--seed", "-3"]) == 2
    assert "--seed" in capsys.readouterr().err


def _subprocess(argv: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_bad_file_through_a_real_process(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(SMALL.replace('kind = "mocap_outage" }', 'kind = "meteor" }'))
    args = ["campaign", "run", str(f), "--out", str(tmp_path / "out")]
    script = Path(sys.executable).with_name("arena")  # the console script of pyproject.toml
    runs = [[sys.executable, "-m", "arena.cli", *args]]
    if script.exists():
        runs.insert(0, [str(script), *args])
    for argv in runs:
        p = _subprocess(argv, tmp_path)
        assert p.returncode == 2, (argv, p.stderr)
        lines = p.stderr.splitlines()
        assert len(lines) == 1, p.stderr
        assert "$.case[1].fault.kind" in lines[0] and "bad.toml" in lines[0]
        assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------- atomic writes


def _leftovers(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name.startswith("."))


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_interrupted_atomic_write_leaves_no_partial_file(tmp_path, exc):
    new = tmp_path / "new.csv"
    with pytest.raises(exc), atomic_write(new) as fh:
        fh.write("half a ")
        raise exc()
    assert not new.exists()
    old = tmp_path / "old.csv"
    old.write_text("complete old content\n")
    with pytest.raises(exc), atomic_write(old) as fh:
        fh.write("half a ")
        fh.flush()
        raise exc()
    assert old.read_text() == "complete old content\n"
    assert _leftovers(tmp_path) == []


def test_failed_replace_and_failed_savefig_leave_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "fig5.png"
    with pytest.raises(OSError), atomic_path(target) as tmp:
        Path(tmp).write_bytes(b"\x89PNG half")
        raise OSError("disk full")
    assert not target.exists() and _leftovers(tmp_path) == []

    def boom(*a, **k):
        raise OSError("rename failed")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError), atomic_write(tmp_path / "x.json") as fh:
        fh.write("{}")
    assert not (tmp_path / "x.json").exists() and _leftovers(tmp_path) == []


def test_trials_csv_writer_interrupted_mid_rows(tmp_path, monkeypatch, small):
    _, out = small
    with open(out / "trials.csv", newline="") as fh:
        rows = [dict(r, seed=int(r["seed"]), trial=int(r["trial"])) for r in csv.DictReader(fh)]
    target = tmp_path / "trials.csv"
    real, calls = metrics._fmt, []

    def flaky(name, value):
        calls.append(name)
        if len(calls) > len(metrics.NAMES) * 2:  # fail in the third row
            raise KeyboardInterrupt
        return real(name, value)

    monkeypatch.setattr(metrics, "_fmt", flaky)
    with pytest.raises(KeyboardInterrupt):
        metrics.write_trials_csv(target, rows)
    assert not target.exists() and _leftovers(tmp_path) == []
    monkeypatch.setattr(metrics, "_fmt", real)
    metrics.write_trials_csv(target, rows)
    assert target.read_bytes() == (out / "trials.csv").read_bytes()


# ------------------------------------------------------------------------ whole result sets


def _set_of(d: Path) -> dict[str, bytes]:
    return {n: (d / n).read_bytes() for n in command.OUTPUTS if (d / n).exists()}


def _old_set_with_own_files(small, out: Path) -> dict[str, bytes]:
    """A previous complete set in ``out`` (seed 12), beside files of the user's own."""
    f, _ = small
    assert _run_cli([str(f), "--out", str(out), "--quiet", "--seed", "12"]) == 0
    (out / "notes.txt").write_text("the user's own\n")
    (out / "plots").mkdir()
    (out / "plots" / "mine.png").write_bytes(b"png")
    os.chmod(out, 0o750)
    return _set_of(out)


def _own_files_kept(out: Path) -> None:
    assert (out / "notes.txt").read_text() == "the user's own\n"
    assert (out / "plots" / "mine.png").read_bytes() == b"png"
    assert sorted(p.name for p in out.iterdir()) == sorted([*command.OUTPUTS, "notes.txt", "plots"])
    assert os.stat(out).st_mode & 0o777 == 0o750
    assert [p.name for p in out.parent.iterdir() if p.name.startswith(".")] == []


def test_outputs_replace_the_previous_set_as_one_and_keep_other_files(small, tmp_path, monkeypatch):
    f, ref = small
    new = _set_of(ref)
    out = tmp_path / "out"
    old = _old_set_with_own_files(small, out)
    assert set(old) == set(command.OUTPUTS) and old["trials.csv"] != new["trials.csv"]
    # interrupted while the new set is being written (its last file, the figure, saved by the
    # figure process): the previous complete set stays, nothing of the new one shows
    from arena.campaign.figure_process import FigureProcess

    real = FigureProcess.finish

    def interrupted(self):
        real(self)
        raise KeyboardInterrupt

    monkeypatch.setattr(FigureProcess, "finish", interrupted)
    assert _run_cli([str(f), "--out", str(out), "--quiet"]) == 130
    assert _set_of(out) == old
    _own_files_kept(out)
    monkeypatch.setattr(FigureProcess, "finish", real)
    # a complete run: the new set at once, the user's files still there
    assert _run_cli([str(f), "--out", str(out), "--quiet"]) == 0
    assert _set_of(out) == new
    _own_files_kept(out)
    # where the directories cannot be exchanged in one step: two renames, the same result
    from arena import atomic

    monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)
    assert _run_cli([str(f), "--out", str(out), "--quiet", "--seed", "12"]) == 0
    assert _set_of(out) == old
    _own_files_kept(out)


def test_sigint_mid_run_leaves_the_previous_set_or_the_new_one(small, tmp_path):
    """A real `arena campaign run` over a directory holding a complete earlier set (and files of
    the user's own) is interrupted with SIGINT at points spread over its whole run, the last
    ones inside the writing: each time the directory holds one complete set, old or new."""
    import shutil
    import signal
    import time

    f, ref = small
    new = _set_of(ref)
    out = tmp_path / "out"
    old = _old_set_with_own_files(small, out)
    argv = [sys.executable, "-m", "arena", "campaign", "run", str(f), "--out", str(out), "--quiet"]
    t0 = time.monotonic()
    subprocess.run(argv, cwd=ROOT, check=True, capture_output=True)
    full = time.monotonic() - t0  # one whole run, start-up to the last file
    seen = set()
    for frac in (0.4, 0.75, 0.85, 0.92, 0.97, 1.02):
        for name, data in old.items():  # back to the earlier set
            (out / name).write_bytes(data)
        p = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        time.sleep(frac * full)
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=60)
        got = _set_of(out)
        assert got in (old, new), (frac, p.returncode, {n: got.get(n) == new.get(n) for n in new})
        if p.returncode == 0:  # it finished before the signal
            assert got == new
        seen.add("new" if got == new else "old")
        _own_files_kept(out)
    assert "old" in seen  # an interrupt landed before the swap at least once
    shutil.rmtree(out)


# ------------------------------------------------------------------------------------- outcomes


def test_outcomes_of_the_examples_campaign():
    c = spec.load(CAMPAIGNS / "examples.toml")
    c = msgspec.structs.replace(c, trials=1)
    r = runner.run(c)
    rows = {row["case"]: row for row in metrics.trial_rows(r)}
    assert rows["baseline"]["outcome"] == "no_fault"
    assert rows["command blip"]["outcome"] == "recovered"
    assert rows["command blip"]["gate_reason"] == "passed"
    assert 0.4 < rows["command blip"]["time_emergency_hover"] < 0.5  # 0.5 s loss - 50 ms timeout
    assert rows["occlusion 1 s"]["outcome"] == "recovered"
    assert rows["command lost"]["outcome"] in ("landed", "floor_in_landing")
    assert rows["command lost"]["time_emergency_hover"] == pytest.approx(2.0, abs=0.01)
    bad = rows["bad estimate"]
    assert bad["outcome"] == "ballistic" and bad["gate_reason"] == "gate_angle"
    assert bad["time_emergency_hover"] == 0.0 and bad["time_motors_off"] > 0.0
    # a free fall from 1.5 m: sqrt(2 g h) = 5.4 m/s, after sqrt(2 h / g) = 0.55 s
    assert bad["impact_speed"] == pytest.approx(math.sqrt(2 * 9.81 * 1.5), abs=0.3)
    # Sec. III: data channel lost alone -> the ground station lands it, no emergency
    assert rows["data loss only"]["outcome"] == "landed_by_ground"
    assert rows["data loss only"]["gate_reason"] == ""
    assert rows["data loss only"]["impact_speed"] < 1.0


def test_paper_campaign_file_matches_section_v_a():
    c = spec.load(CAMPAIGNS / "paper_fig5.toml")
    assert [k.initial_speed for k in c.case] == [0.0, 1.0, 2.0, 4.0, 8.0]
    assert all(c.trials_of(k) == 10 for k in c.case)
    for k in c.case:
        f = k.fault
        assert (f.kind, f.trigger, f.at, f.duration) == ("mocap_outage", "x_crosses", 0.0, None)
    fw = c.firmware
    assert (fw.zeta, fw.omega_n, fw.update_delay_steps, c.link.update_rate_hz) == (0.7, 2, 21, 10)
    # N = 21 steps is the mocap + data-channel latency
    assert round((c.link.mocap_delay + c.link.data_delay) / 1.25e-3) == 21
    ideal = spec.load(CAMPAIGNS / "ideal_fig5.toml")
    assert ideal.vehicle.feedforward() == (0.0, 0.0)
    assert msgspec.structs.replace(ideal.vehicle, offboard_drag=True) == spec.IDEAL_VEHICLE
    assert [k.initial_speed for k in ideal.case] == [k.initial_speed for k in c.case]


def test_paper_campaign_reproduces_section_v_c():
    """campaigns/paper_fig5.toml, as README's tour runs it, against the paper's Sec. V-C: every mean
    within +-30 % (speed after the 2 s hover from 0, 1, 2 and 4 m/s; from 8 m/s the floor hit
    before the 2 s are up, its speed and the kinetic energy lost), and the overshoot: the final
    velocity points opposite the initial one in every moving trial. One error model for all
    cases. (The paper's slight climb from hover is not reproduced: docs/campaigns.md says why.)"""
    from arena.campaign.compare import PAPER_FLOOR, PAPER_SPEED_AFTER_HOVER

    c = msgspec.structs.replace(spec.load(CAMPAIGNS / "paper_fig5.toml"), ideal_too=False)
    rows = metrics.trial_rows(runner.run(c))
    by_speed: dict[float, list[dict]] = {}
    for row in rows:
        by_speed.setdefault(float(row["initial_speed"]), []).append(row)

    def mean(v0: float, key: str) -> float:
        return float(np.mean([r[key] for r in by_speed[v0]]))

    for v0, paper in PAPER_SPEED_AFTER_HOVER.items():
        assert mean(v0, "speed_after_hover") == pytest.approx(paper, rel=0.3), v0
    for v0, paper in PAPER_FLOOR.items():
        hits = [r for r in by_speed[v0] if r["outcome"] == "floor_in_hover"]
        assert len(hits) > len(by_speed[v0]) / 2  # "hits the floor before 2 s"
        assert mean(v0, "impact_speed") == pytest.approx(paper["impact_speed"], rel=0.3)
        assert mean(v0, "ke_reduction") == pytest.approx(paper["ke_reduction"], rel=0.3)
    moving = [r for r in rows if r["initial_speed"] > 0]
    assert all(r["final_vx_sign"] == -1 for r in moving if not math.isnan(r["final_vx_sign"]))


# ------------------------------------------------------------------------------------- analytic


@pytest.mark.parametrize("zeta", [0.3, 0.7, 1.0, 1.5])
def test_analytic_solves_eq_25(zeta):
    wn, v0, a0, h = 2.0, 1.3, -0.7, 1e-4
    v = analytic.velocity
    assert v(0.0, v0, zeta, wn, a0) == pytest.approx(v0)
    assert (v(h, v0, zeta, wn, a0) - v(-h, v0, zeta, wn, a0)) / (2 * h) == pytest.approx(a0, 1e-5)
    for t in (0.3, 1.0, 2.0):
        d1 = (v(t + h, v0, zeta, wn, a0) - v(t - h, v0, zeta, wn, a0)) / (2 * h)
        d2 = v(t + h, v0, zeta, wn, a0) - 2 * v(t, v0, zeta, wn, a0) + v(t - h, v0, zeta, wn, a0)
        d2 /= h * h
        assert d2 + 2 * zeta * wn * d1 + wn * wn * v(t, v0, zeta, wn, a0) == pytest.approx(
            0, abs=1e-4
        )
    # the three closed forms meet at zeta = 1
    for z in (1 - 1e-6, 1 + 1e-6):
        assert v(2.0, v0, z, wn, a0) == pytest.approx(v(2.0, v0, 1.0, wn, a0), abs=1e-5)


def test_ideal_vehicle_follows_the_analytic_prediction():
    c = spec.load(CAMPAIGNS / "ideal_fig5.toml")
    c = msgspec.structs.replace(c, trials=1, case=c.case[:4], duration=3.0)
    r = runner.run(c)
    for row, t in zip(metrics.trial_rows(r), r.trials, strict=True):
        predicted = analytic.speed_after(2.0, t.initial_speed, 0.7, 2.0)
        assert row["speed_after_hover"] == pytest.approx(predicted, abs=0.03), t.case
        if t.initial_speed > 0:
            assert row["final_vx_sign"] == -1.0  # (25) with zeta = 0.7 overshoots by t = 2 s
    # the paper's design figure: from 1 m/s, |v(2 s)| = 0.04 m/s
    assert analytic.speed_after(2.0, 1.0, 0.7, 2.0) == pytest.approx(0.0416, abs=1e-4)


def test_floor_contacts_are_classified_by_phase():
    """Weak rotors (true thrust factors below the firmware's 1) sink the vehicle: fast enough to
    hit the floor in the 2 s hover, or just enough to meet it early in the crash landing."""
    c = spec.decode(
        'name = "sink"\nseed = 1\ntrials = 3\nduration = 6.0\n'
        '[[case]]\nname = "hover"\ninitial_speed = 0.0\nfault = { kind = "mocap_outage" }\n'
    )
    b, trials = runner.build(c)
    b.pp["gamma"][0] = 0.8  # -2 m/s^2 in hover: the floor after ~1.2 s
    b.pp["gamma"][1] = 0.95  # -0.5 m/s^2: 1 m lower than measured when the landing starts
    rec = runner.simulate(b, c.duration)
    r = runner.Result(c, trials, b, rec, runner.REC_EVERY, 0.0)
    rows = metrics.trial_rows(r)
    assert [row["outcome"] for row in rows] == ["floor_in_hover", "floor_in_landing", "landed"]
    assert rows[0]["time_to_floor"] < 2.0 and math.isnan(rows[0]["speed_after_hover"])
    assert rows[0]["impact_speed"] == pytest.approx(math.sqrt(2 * 0.2 * 9.81 * 1.5), rel=0.1)
    assert rows[1]["climb_in_hover"] == pytest.approx(-0.5 * 0.05 * 9.81 * 2.0**2, rel=0.1)
    # the ideal vehicle: exactly 1.5 m in sqrt(2 h / a) s, touching down at 1.73 m/s
    assert rows[2]["impact_speed"] == pytest.approx(math.sqrt(2 * 1.0 * 1.5), rel=0.02)
    assert rows[2]["climb_in_hover"] == pytest.approx(0.0, abs=0.01)


def test_a_vehicle_offset_is_the_same_in_every_trial_and_climbs_from_hover():
    """thrust_factor_offset is the vehicle's own calibration error, shared by all its trials:
    rotors giving 1 % more than the firmware believes lift it by g delta T^2 / 2 = 0.20 m in the
    2 s hover, every trial, while the per-trial draws scatter each rotor around that offset."""
    text = (
        'name = "one vehicle"\nseed = 3\ntrials = 6\nduration = 3.0\n'
        "[vehicle]\nthrust_factor_offset = [0.01, 0.01, 0.01, 0.01]\n"
        "thrust_factor_sigma = 0.001\n"
        '[[case]]\nname = "hover"\ninitial_speed = 0.0\nfault = { kind = "mocap_outage" }\n'
    )
    c = spec.decode(text)
    rows = metrics.trial_rows(runner.run(c))
    gammas = np.array([[r[f"gamma_{i}"] for i in range(1, 5)] for r in rows])
    assert gammas.mean() == pytest.approx(1.01, abs=0.001)
    assert gammas.std() > 0  # the per-trial draws still differ
    for r in rows:
        assert r["climb_in_hover"] == pytest.approx(0.5 * 0.01 * 9.81 * 2.0**2, rel=0.15)
    bad = text.replace("[0.01, 0.01, 0.01, 0.01]", "[0.01, 0.01, 0.3, 0.01]")
    with pytest.raises(spec.UsageError, match="thrust_factor_offset"):
        spec.decode(bad)
