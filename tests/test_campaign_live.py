"""`arena campaign run FILE --backend zenoh`: the same campaign file on the live fleet.

One end-to-end run with real processes on loopback (router, mocap service, one vehicle process
hosting 6 vehicles, the ground station in the campaign process), ~25 s (more if the host is so
loaded that a trial must be flown again), one interrupted run and one with no router to find:
those are marked ``live``. The rest is fast.
"""

from __future__ import annotations

import csv
import functools
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from arena import cli
from arena.campaign import live, metrics, runner, spec
from tests.live_helpers import wait_for
from vehicle.firmware import transitions

ARENA = [sys.executable, "-c", "import sys; from arena.cli import main; sys.exit(main())"]

TINY = """
name = "live_tiny"
seed = 5
trials = 3
duration = 5.0
lead_time = 0.5
height = 1.5

# not the ideal vehicle: campaigns/paper_fig5.toml's Hummingbird error model (drag at the hubs,
# motor lag, gyro noise, residual gyro bias and thrust-factor errors drawn per trial), flown by
# the live vehicle processes with the simulator's own per-trial draws.
[vehicle]
gyro_bias_sigma = 0.005236
thrust_factor_sigma = 0.01
rotor_drag = 0.4467
hub_height = 0.05
frame_drag_xy = 0.01
frame_drag_z = 0.02
motor_tau = 0.005
gyro_noise = 0.0008727
mocap_pos_noise = 0.0001
mocap_att_noise_deg = 0.1

[[case]]
name = "hover"
initial_speed = 0.0
fault = { kind = "mocap_outage", trigger = "x_crosses", at = 0.0 }

[[case]]
name = "1 m/s"
initial_speed = 1.0
fault = { kind = "mocap_outage", trigger = "x_crosses", at = 0.0 }
"""


# ------------------------------------------------------------------ the recorded-array metrics


@pytest.mark.parametrize("name", ["live_smoke", "examples"])
def test_a_trial_measured_from_its_recording_gives_the_simulators_row(name):
    """A simulated trial measured from its own 100 Hz recording, as a live trial is
    (metrics.from_recording), gives the row of its exact measurement (metrics.from_batch), to the
    recording's resolution: both backends' rows mean the same."""
    c = spec.load(f"campaigns/{name}.toml")
    r = runner.run(c)
    for t in r.trials:
        i = t.index
        a = metrics.row(metrics.from_batch(r, t))
        rec = r.rec[i][~np.isnan(r.rec[i][:, 0])].astype(float)
        fw = r.batch.fw[i]
        b = metrics.row(
            metrics.from_recording(
                t, rec, transitions(fw), int(fw["phase"]), float(r.batch.sim["t_onset"][i]),
                float(rec[-1, 0]) + 0.01, landing_time=float(fw["landing_time"]),
            )
        )  # fmt: skip
        assert tuple(b) == metrics.AIDED_NAMES  # the paper's columns and the aided ones
        for k in metrics.NAMES:
            if k in metrics.TEXT_COLUMNS or k in metrics.ID_COLUMNS:
                assert a[k] == b[k], (t.case, k)
            elif k == "ke_reduction":
                assert a[k] == pytest.approx(b[k], abs=0.1, nan_ok=True), (t.case, k)
            else:
                assert a[k] == pytest.approx(b[k], abs=0.02, nan_ok=True), (t.case, k)


def test_clock_envelope_follows_a_resync():
    """The clock offset is a sliding minimum: a vehicle that re-anchored its schedule (its clock
    jumped back by 0.3 s against ours) is mapped right on both sides of the jump."""
    t = np.arange(0.0, 4.0, 0.005)
    recv = t + 100.0 + 0.001 + 0.002 * np.random.default_rng(1).random(len(t))
    recv[t >= 2.0] += 0.3
    env = live.envelope(recv, t)
    assert live.local_offset(recv, env, 100.5) == pytest.approx(100.001, abs=5e-4)
    assert live.local_offset(recv, env, 103.8) == pytest.approx(100.301, abs=5e-4)


# --------------------------------------------------------------------------- bad arguments


def _one_line_exit_2(capsys, argv):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "error" in err, err
    return err


def test_bad_backend_and_connect_exit_2_with_one_line(tmp_path, capsys):
    f = "campaigns/live_smoke.toml"
    out = str(tmp_path / "o")
    assert "--backend 'meteor'" in _one_line_exit_2(
        capsys, ["campaign", "run", f, "--out", out, "--backend", "meteor"]
    )
    assert "not a Zenoh endpoint" in _one_line_exit_2(
        capsys, ["campaign", "run", f, "--out", out, "--backend", "zenoh", "--connect", "nope"]
    )
    assert "--connect needs --backend zenoh" in _one_line_exit_2(
        capsys, ["campaign", "run", f, "--out", out, "--connect", "tcp/127.0.0.1:1"]
    )
    # a live vehicle's onboard estimate cannot be corrupted: refused before anything starts
    assert "corrupt_theta_deg" in _one_line_exit_2(
        capsys, ["campaign", "run", "campaigns/examples.toml", "--out", out, "--backend", "zenoh"]
    )


@pytest.mark.live
def test_connect_to_no_router_exits_2_with_one_line(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = subprocess.run(
        [*ARENA, "campaign", "run", "campaigns/live_smoke.toml", "--out", str(tmp_path / "o"),
         "--backend", "zenoh", "--connect", f"tcp/127.0.0.1:{port}", "--quiet"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert p.returncode == 2, p.stderr
    lines = [x for x in p.stderr.splitlines() if x.strip() and "live process logs" not in x]
    assert len(lines) == 1 and "no router answers" in lines[0], p.stderr


# ------------------------------------------------------------------------------ end to end


def _gone(pid: int) -> bool:
    try:
        os.killpg(pid, 0)  # each child led its own process group
    except ProcessLookupError:
        return True
    return False


@pytest.mark.live
def test_live_campaign_end_to_end_agrees_with_the_simulator(tmp_path, capsys, monkeypatch):
    f = tmp_path / "tiny.toml"
    f.write_text(TINY)
    pids: list[int] = []
    monkeypatch.setattr(
        live, "run", functools.partial(live.run, on_processes=lambda p: pids.extend(p))
    )
    assert cli.main(["campaign", "run", str(f), "--out", str(tmp_path / "sim"), "--quiet"]) == 0
    rc = cli.main(
        ["campaign", "run", str(f), "--out", str(tmp_path / "live"), "--backend", "zenoh",
         "--quiet"]
    )  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    # every process it started is gone (router, mocap, vehicles)
    assert len(set(pids)) >= 3
    assert all(_gone(p) for p in set(pids)), pids

    def rows(d):
        with open(tmp_path / d / "trials.csv", newline="") as fh:
            return list(csv.DictReader(fh))

    sim_rows, live_rows = rows("sim"), rows("live")
    assert tuple(live_rows[0]) == tuple(sim_rows[0]) == metrics.NAMES
    assert [(r["case"], r["trial"], r["seed"]) for r in live_rows] == [
        (r["case"], r["trial"], r["seed"]) for r in sim_rows
    ]
    # each live trial flew its simulator twin's drawn errors (non-zero: a non-ideal model)
    drawn = ("gyro_bias_p", "gyro_bias_q", "gyro_bias_r", "gamma_1", "gamma_2", "gamma_3")
    for a, b in zip(sim_rows, live_rows, strict=True):
        assert [float(a[k]) for k in drawn] == pytest.approx([float(b[k]) for k in drawn])
        assert float(b["gyro_bias_q"]) != 0.0
    # every trial landed through the fail-safe (the thrust-factor draws decide whether it settled
    # before the floor: landed, or reached it in the last few cm of the crash landing)
    assert {r["outcome"] for r in live_rows} <= {"landed", "floor_in_landing"}
    for r in live_rows:
        assert r["gate_reason"] == "passed"
        assert 1.9 < float(r["time_emergency_hover"]) < 2.1

    def no_nan(token):
        raise AssertionError(f"summary.json holds {token}")

    s_sim = json.loads((tmp_path / "sim" / "summary.json").read_text())
    s_live = json.loads((tmp_path / "live" / "summary.json").read_text(), parse_constant=no_nan)
    assert s_live["backend"] == "zenoh" and s_sim["backend"] == "sim"
    assert set(s_sim) <= set(s_live)
    for a, b in zip(s_sim["cases"], s_live["cases"], strict=True):
        assert set(a) == set(b) and set(a["mean"]) == set(b["mean"])
    for name in ("comparison.md", "fig5.png"):
        assert (tmp_path / "live" / name).stat().st_size > 0
    report = live.agreement(s_sim, s_live)
    bad = [r for r in report if not r["ok"]]
    assert not bad, live.agreement_table(report) + json.dumps(s_live["live"])
    assert not math.isnan(s_live["cases"][1]["mean"]["speed_after_hover"])


NET = """
name = "live_net"
seed = 3
trials = 1
duration = 5.0
lead_time = 0.5
height = 1.0

[[case]]
name = "line into the net"
initial_speed = 2.0
"""


@pytest.mark.live
def test_live_trial_flown_into_the_net_is_outcome_net_as_in_the_simulator(tmp_path, capsys):
    """A line at 2 m/s to the +x net, no fault: on both backends the ground station finds the
    vehicle outside the arena volume and hands it to its fail-safe; the net catches it (outcome
    net). Live, that departure from offboard control is the ground station's and not the host's:
    the trial is not flown again for it."""
    f = tmp_path / "net.toml"
    f.write_text(NET)
    for backend in ("sim", "zenoh"):
        out = tmp_path / backend
        rc = cli.main(
            ["campaign", "run", str(f), "--out", str(out), "--backend", backend, "--quiet"]
        )
        assert rc == 0, capsys.readouterr().err
        with open(out / "trials.csv", newline="") as fh:
            (row,) = list(csv.DictReader(fh))
        assert row["outcome"] == "net" and row["left_arena"] == "1", (backend, row)
        s = json.loads((out / "summary.json").read_text())
        assert s["cases"][0]["outcomes"]["net"] == 1
        if backend == "zenoh":  # the host may disturb a run on a loaded machine; the net may not
            why = [w for ws in s["live"]["retried"].values() for w in ws]
            assert not [w for w in why if "mocap_lost" in w], why


def _children(pid: int) -> set[int]:
    out = set()
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid == pid:
                out.add(int(d))
    return out


@pytest.mark.live
def test_ctrl_c_stops_every_process(tmp_path):
    import signal

    p = subprocess.Popen(
        [*ARENA, "campaign", "run", "campaigns/live_smoke.toml", "--out", str(tmp_path / "o"),
         "--backend", "zenoh", "--quiet"],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    kids: set[int] = set()

    def started() -> bool:
        assert p.poll() is None, f"the campaign exited {p.returncode}: {p.stderr.read()}"
        kids.update(_children(p.pid))
        return len(kids) >= 3  # router, mocap, vehicles

    try:
        wait_for(started, 30.0, "the campaign's router, mocap and vehicles", 0.1, lambda: kids)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
        assert p.returncode == 130, err
        assert all(_gone(k) for k in kids), kids
        assert not (tmp_path / "o" / "trials.csv").exists()
    finally:  # a failed test leaves nothing running either
        if p.poll() is None:
            kids.update(_children(p.pid))
            p.kill()
            p.communicate(timeout=30)
        for k in kids:
            try:
                os.killpg(k, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


def test_outcomes_agree_but_for_one_trial_across_the_landing_boundary():
    from arena.campaign.live.agreement import outcomes_agree

    assert outcomes_agree(
        {"landed": 1, "floor_in_landing": 2}, {"landed": 2, "floor_in_landing": 1}
    )
    assert outcomes_agree({"landed": 3, "ballistic": 0}, {"landed": 3})
    assert not outcomes_agree({"landed": 3}, {"landed": 1, "floor_in_landing": 2})  # two cross
    assert not outcomes_agree({"landed": 3}, {"landed": 2, "floor_in_hover": 1})
    assert not outcomes_agree({"landed": 3}, {"landed": 2})
