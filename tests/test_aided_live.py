"""The aided profile in the live fleet: `arena up --firmware aided` flies it, `arena status`
shows it, an occlusion ends in a detected touchdown, and what the learners identified is kept
in the state directory for the vehicles' next flight."""

from __future__ import annotations

import csv
import json
import os
import subprocess

import pytest
from live_helpers import ROOT, ArenaUp, run_tool, wait_for

from arena.launcher import ARENA
from channels import credentials


def _status(up: ArenaUp) -> dict:
    out = run_tool(up.tool("status", "--json"), up.env)
    return {d["id"]: d for d in json.loads(out.stdout)}


@pytest.mark.live
def test_aided_fleet_lands_softly_and_remembers(tmp_path):
    up = ArenaUp(2, "--firmware", "aided", "--mission", "hover", "--no-dashboard", state=tmp_path)
    try:
        up.wait_flying()
        rows = _status(up)
        assert {r["firmware"] for r in rows.values()} == {"aided"}
        inject = up.tool("inject", "occlusion", "v01", "--for", "20")
        assert subprocess.run(inject, cwd=ROOT, env=up.env, timeout=30).returncode == 0
        seen: list[tuple[str, str]] = []

        def landed() -> bool:
            r = _status(up)["v01"]
            seen.append((r["phase"], r["reason"]))
            return r["phase"] == "idle"

        wait_for(landed, 30.0, "v01 idle after its soft landing", poll=0.3)
        phases = [p for p, _ in seen]
        assert "soft_landing" in phases, seen
        assert seen[-1] == ("idle", "touchdown"), seen  # the motors stopped on the floor
        assert _status(up)["v02"]["phase"] == "offboard"  # the other flies on
    finally:
        up.stop()
    assert up.proc.returncode == 130 or up.proc.returncode == 0, "".join(up.lines[-20:])
    kept_file = tmp_path / "learnt" / "fma" / "v02.json"
    assert kept_file.exists(), "".join(up.lines[-40:])
    kept = json.loads(kept_file.read_text())
    assert kept["n_learnt"] > 20 and kept["kd_hat"] > 0.0


LIVE_BOTH = """
name = "live_aided"
seed = 3
trials = 1
duration = 7.0
lead_time = 0.5
height = 1.0
profiles = ["paper", "aided"]

[vehicle]
rotor_drag = 0.4467
gyro_noise = 0.0008727
accel_noise = 0.003924
accel_bias_sigma = 0.02

[[case]]
name = "hover"
initial_speed = 0.0
fault = { kind = "mocap_outage", trigger = "x_crosses", at = 0.0 }
"""


@pytest.mark.live
def test_a_live_campaign_flies_each_profile_and_the_aided_one_lands_softly(tmp_path):
    f = tmp_path / "both.toml"
    f.write_text(LIVE_BOTH)
    out = tmp_path / "live"
    argv = [*ARENA, "campaign", "run", str(f), "--out", str(out), "--backend", "zenoh", "--quiet"]
    env = {**os.environ, credentials.STATE_ENV: str(tmp_path / "state")}
    done = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    with open(out / "trials.csv", newline="") as fh:
        rows = {r["profile"]: r for r in csv.DictReader(fh)}
    assert set(rows) == {"paper", "aided"}
    aided, paper = rows["aided"], rows["paper"]
    assert aided["outcome"] == "landed" and float(aided["impact_speed"]) <= 1.0
    assert float(aided["time_soft_landing"]) > 1.0 and aided["landing_timeout"] == "0"
    assert float(paper["time_crash_landing"]) > 0.5  # the paper's timed fall, as written
    assert (out / "fig5_aided.png").stat().st_size > 0
