"""The aided profile in the live fleet: `arena up --firmware aided` flies it, `arena status`
shows it, an occlusion ends in a detected touchdown, and what the learners identified is kept
in the state directory for the vehicles' next flight."""

from __future__ import annotations

import json
import subprocess

from live_helpers import ROOT, ArenaUp, wait_for


def _status(up: ArenaUp) -> dict:
    out = subprocess.run(
        up.tool("status", "--json"),
        cwd=ROOT,
        env=up.env,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 0, out.stderr
    return {d["id"]: d for d in json.loads(out.stdout)}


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
    kept = json.loads((tmp_path / "learnt" / "fma" / "v02.json").read_text())
    assert kept["n_learnt"] > 20 and kept["kd_hat"] > 0.0
