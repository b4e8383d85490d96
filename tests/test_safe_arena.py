"""A safe shared arena: the nets and the ceiling catch a vehicle (vehicle.plant), the ground
station's stage machine treats a vehicle outside the arena volume or racing as lost control
(arena.stages: LOST, then DOWN), a vehicle landed for a data cut flies again once its link is
back, whatever its own entry gate did meanwhile, and campaigns report a caught trial as ``net``.

The stage machine is driven with synthetic frames and telemetry (no processes, no clock), the
plant and the simulator directly; the live end-to-end checks are in tests/test_live_fleet.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from arena import ground, missions, sim, stages
from arena.campaign import metrics, runner, spec
from arena.sim import Rec
from vehicle import host, plant
from vehicle import hummingbird as hb
from vehicle.firmware import transitions
from vehicle.phases import (
    EMERGENCY_HOVER,
    MOTORS_OFF,
    OFFBOARD,
    R_CAUSE_CLEARED,
    R_GATE_UPDATE_AGE,
    R_MOCAP_LOST,
)

DT = hb.DT
HOVER_F = hb.MASS * hb.G / 4.0  # N per rotor


# ------------------------------------------------------------------------------------ the plant


def _plant(pos, vel, **params):
    ps = plant.hover_state(1, pos[2])
    ps["pos"][0] = pos
    ps["vel"][0] = vel
    return ps, plant.PLANT_PARAMS.new(1, **params)


def _fly(ps, pp, seconds: float, f_cmd, t0: float = 0.0) -> list[tuple[float, ...]]:
    """Step the plant under fixed motor commands; (t, x, y, z, vz, f_total) after each step."""
    out = []
    f = np.asarray(f_cmd, dtype=float)
    for k in range(int(round(seconds / DT))):
        t = t0 + k * DT
        plant.step(ps[0], pp[0], f, t, DT)
        r = ps[0]
        out.append((t + DT, r["pos"][0], r["pos"][1], r["pos"][2], r["vel"][2], r["f"].sum()))
    return out


def test_a_net_catches_the_vehicle_it_stops_falls_and_stays_down_until_freed():
    ps, pp = _plant((4.9, 1.0, 1.0), (2.0, 0.0, 0.0))
    full = [hb.F_MAX] * 4  # whatever the firmware commands: the rotors are in the net
    hover = [HOVER_F] * 4
    path = _fly(ps, pp, 0.2, hover)
    r = ps[0]
    # 0.1 m at 2 m/s: caught at the net after 0.05 s, where it reached it
    assert r["caught"] and r["left_arena"]
    assert r["caught_t"] == pytest.approx(0.05, abs=2 * DT)
    assert r["caught_pos"][0] == 5.0 and r["caught_pos"][1] == pytest.approx(1.0)
    assert r["caught_pos"][2] == pytest.approx(1.0, abs=1e-3)
    path += _fly(ps, pp, 1.0, full, 0.2)
    after = [p for p in path if p[0] > r["caught_t"]]
    assert all(p[1] == 5.0 and p[2] == pytest.approx(1.0) for p in after)  # on the net
    assert all(p[5] == 0.0 for p in after)  # no thrust at full command
    # a free fall from where it was caught: 1 m in sqrt(2 h / g)
    t_fall = math.sqrt(2.0 * float(r["caught_pos"][2]) / hb.G)
    assert r["on_floor"] and r["pos"][2] == 0.0
    assert r["impact_t"] == pytest.approx(r["caught_t"] + t_fall, abs=2 * DT)
    assert r["impact_speed"] == pytest.approx(math.sqrt(2.0 * hb.G * r["caught_pos"][2]), rel=0.01)
    # it stays down, rotors fouled, at full command
    rest = _fly(ps, pp, 1.0, full, 1.2)
    assert all(p[3] == 0.0 and p[5] == 0.0 for p in rest)
    # powered on again: taken out of the net, put down inside it; its rotors work again
    plant.free(ps[0], pp[0])
    assert not r["caught"] and r["pos"][0] == 5.0 - plant.FREED_INSIDE and r["pos"][2] == 0.0
    assert not np.isnan(r["caught_t"])  # the record of the catch is kept
    _fly(ps, pp, 0.5, full, 2.2)
    assert r["pos"][2] > 0.5 and not r["caught"]


def test_the_ceiling_catches_a_climbing_vehicle_and_y_nets_too():
    ps, pp = _plant((0.0, 0.0, 9.9), (0.0, 0.0, 1.0))
    _fly(ps, pp, 0.2, [HOVER_F] * 4)
    r = ps[0]
    assert (
        r["caught"]
        and r["caught_pos"][2] == 10.0
        and r["caught_t"] == pytest.approx(0.1, abs=2 * DT)
    )
    _fly(ps, pp, 2.0, [hb.F_MAX] * 4, 0.2)
    assert r["on_floor"] and r["impact_speed"] == pytest.approx(math.sqrt(2 * hb.G * 10), rel=0.01)
    ps, pp = _plant((0.0, -4.95, 1.0), (0.0, -1.0, 0.0))
    _fly(ps, pp, 0.1, [HOVER_F] * 4)
    assert ps[0]["caught"] and ps[0]["caught_pos"][1] == -5.0


def test_in_open_space_a_vehicle_flies_through_the_nets_and_it_is_recorded():
    ps, pp = _plant((4.9, 0.0, 1.0), (2.0, 0.0, 0.0), nets=False)
    _fly(ps, pp, 0.2, [HOVER_F] * 4)
    r = ps[0]
    assert r["left_arena"] and not r["caught"] and r["pos"][0] > 5.2 and r["f"].sum() > 0.0


def test_power_on_takes_a_caught_vehicle_out_of_the_net():
    fw, fp, ps, pp = host.new_fleet([(4.8, 0.0)], [1])
    ps["on_floor"] = False
    ps["pos"][0] = (4.99, 0.0, 1.0)
    ps["vel"][0] = (1.0, 0.0, 0.0)
    host.step_hosted(fw, fp, ps, pp, np.zeros(1, np.bool_), 0.0, host.UPDATE_ROW.new(1), 0)
    for k in range(20):
        host.step_hosted(fw, fp, ps, pp, np.zeros(1, np.bool_), k * DT, host.UPDATE_ROW.new(1), 0)
    assert ps["caught"][0]
    host.power_on(fw, ps, pp, 0, 1.0)
    assert not ps["caught"][0] and tuple(ps["pos"][0]) == (5.0 - plant.FREED_INSIDE, 0.0, 0.0)


# -------------------------------------------------------------------------------- the simulator


def test_a_simulated_vehicle_flown_into_the_net_is_caught_and_falls():
    """Trials flying lines at the +x net: the ground station finds each out of the arena volume
    and sends the mocap-lost flag, so the firmware's fail-safe holds it before the net; the net
    catches it (the emergency hover cannot stop it in 0.1 m) and it falls, motors idle."""
    b = sim.new_batch(3, seeds=[1, 2, 3])
    for i, (x0, v) in enumerate([(3.0, 2.0), (2.0, 4.0), (0.0, 0.0)]):
        b.mission["kind"][i] = missions.LINE
        b.mission["p0"][i] = (x0, 0.0, 1.0)
        b.mission["v"][i] = (v, 0.0, 0.0)
    sim.prepare(b)
    rec = sim.run(b, 6.0, rec_every=1)
    for i in (0, 1):
        ps, fw = b.ps[i], b.fw[i]
        assert ps["caught"] and ps["caught_pos"][0] == 5.0, i
        assert ps["caught_pos"][2] == pytest.approx(1.0, abs=0.05)
        assert ps["on_floor"] and ps["pos"][0] == 5.0 and ps["pos"][2] == 0.0
        # a free fall from the net to the floor
        fall = ps["impact_t"] - ps["caught_t"]
        assert fall == pytest.approx(math.sqrt(2 * ps["caught_pos"][2] / hb.G), abs=2 * DT)
        tr = transitions(fw)
        assert tr[0][1:] == (OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST), tr  # the ground's flag
        assert tr[0][0] < ps["caught_t"]  # before the net
        assert not any(d == OFFBOARD for _, _, d, _ in tr)  # never handed back
        assert b.gs["losses"][i] == 1 and b.gs["stage"][i] == stages.DONE
        # never shown offboard at the net
        r = rec[i][~np.isnan(rec[i][:, 0])]
        assert np.abs(r[r[:, Rec.phase] == OFFBOARD, Rec.x]).max() < 5.0
    assert not b.ps["caught"][2] and b.gs["losses"][2] == 0 and b.fw["phase"][2] == OFFBOARD


def test_a_simulated_data_cut_lands_and_flies_again_after_the_gate_cut_the_motors():
    """Sec. III in the simulator, a hover mission: the data link down for 8 s. The ground station
    lands the vehicle and stops commanding it; its entry gate then cuts the motors (the last
    update is over 2 s old); once the link is back the ground station takes it off again."""
    b = sim.new_batch(1, seeds=[5])
    b.gp["task"] = stages.HOVER
    b.gp["height"] = 1.0
    b.gs["home"] = (0.0, 0.0)
    b.mission["p0"] = (0.0, 0.0, 1.0)
    b.sim["fault_kind"] = sim.DATA_LOSS
    b.sim["trigger_value"] = 1.0
    b.sim["duration"] = 8.0
    sim.prepare(b)
    sim.run(b, 16.0)
    tr = transitions(b.fw[0])
    dst = [(d, r) for _, _, d, r in tr]
    assert (MOTORS_OFF, R_GATE_UPDATE_AGE) in dst, tr
    assert dst[-1] == (OFFBOARD, R_CAUSE_CLEARED), tr
    off = next(t for t, _, d, _ in tr if d == MOTORS_OFF)
    back = tr[-1][0]
    assert 3.0 < off < 9.0 < back, tr  # cut while the link was down, back after it returned
    assert b.gs["landings"][0] == 1 and stages.STAGES[b.gs["stage"][0]] == "mission"
    assert b.ps["pos"][0][2] == pytest.approx(1.0, abs=0.05) and b.fw["phase"][0] == OFFBOARD


# ------------------------------------------------------------------ the stage machine, synthetic


class Station:
    """One vehicle (v01, pad (-3, -3)) under a Ground, fed synthetic frames every 5 ms: the
    vehicle moves towards ``goal`` at ``speed`` m/s (teleports read as racing)."""

    def __init__(self, kind: str = "hover"):
        self.g = ground.Ground(ground.MissionSpec(kind=kind, height=1.0))
        self.tr = self.g.add("v01", 0.0)
        self.frames = np.zeros((1, 9))
        self.upd, self.due = np.zeros((1, 10)), np.zeros(1, dtype=np.bool_)
        self.t = 0.0
        self.pos = np.array([-3.0, -3.0, 0.0])
        self.goal = self.pos.copy()
        self.speed = 0.5
        self.seen = True  # mocap sees it: a frame every step
        self.owner = self.g.owner  # whose lease it reports
        self.stages: list[tuple[float, str]] = []

    def run(self, seconds: float, phase: str | None = None, reason: str = "none") -> list:
        """Frames, telemetry (None: silent), stages and commands; the commands sent (t, cmd)."""
        cmds = []
        end = self.t + seconds
        while self.t < end - 1e-9:
            t = self.t
            d = self.goal - self.pos
            n = float(np.linalg.norm(d))
            step = self.speed * 0.005
            self.pos = self.goal.copy() if n <= step else self.pos + d * (step / n)
            self.frames[0] = (self.tr.index, t, *self.pos, 1.0, 0.0, 0.0, 0.0)
            self.g.ingest(self.frames, int(self.seen), t, self.upd, self.due)
            if phase is not None:
                self.g.heard("v01", phase, reason, t, owner=self.owner)
            self.g.update_stages(t)
            st = self.g.stage("v01")
            if not self.stages or self.stages[-1][1] != st:
                self.stages.append((t, st))
            cmds += [(t, c.copy()) for _, c in self.g.step_commands(t)]
            self.t += 0.005
        return cmds

    def stage(self) -> str:
        return self.g.stage("v01")

    def flying(self) -> None:
        """Calibrated, taken off, at its hover point at 1 m."""
        self.run(0.3, "idle")
        assert self.stage() == "takeoff"
        self.goal = np.array([-3.0, -3.0, 1.0])
        self.run(2.5, "offboard")
        assert self.stage() == "mission"


def test_ground_stage_machine_vehicle_at_a_net_lost_down_until_powered_on():
    s = Station()
    s.flying()
    # it drifts to the -x net at 1 m/s (its controller has failed): at x = -4.9 it is outside
    # the arena volume, and the flagged command goes out in the same pass
    s.goal, s.speed = np.array([-5.0, -3.0, 1.0]), 1.0
    cmds = s.run(2.2, "offboard")
    t_lost = next(t for t, st in s.stages if st == "lost")
    x_lost = -3.0 - 1.0 * (t_lost - (s.t - 2.2))
    assert x_lost == pytest.approx(-4.9, abs=0.03)
    flagged = [(t, c) for t, c in cmds if t >= t_lost]
    assert flagged[0][0] == t_lost and all(c[4] == 0.0 for _, c in flagged)
    assert all(c[4] == 1.0 for t, c in cmds if t < t_lost)
    assert all(c[:4].tolist() == [0.0] * 4 for _, c in flagged)
    # caught by the net, it falls (fast: still lost); its fail-safe runs, commands stay flagged
    s.goal, s.speed = np.array([-5.0, -3.0, 0.0]), 4.0
    cmds = s.run(1.0, "emergency_hover")
    assert s.stage() == "lost" and cmds and all(c[4] == 0.0 for _, c in cmds)
    cmds = s.run(0.5, "idle")  # the fail-safe is done
    assert s.stage() == "down"
    assert s.run(3.0, "idle") == [] and s.stage() == "down"  # stays down, not commanded
    # powered on again (it reports its power-on calibration): from scratch; but it lies at the
    # net, outside the volume: not taken off there
    assert s.run(0.5, "idle", "calibrating") == [] and s.stage() == "wait"
    assert s.run(2.0, "idle") == [] and s.stage() == "wait"
    # taken out of the net, put down inside and powered on: it takes off again
    s.pos = s.goal = np.array([-4.5, -3.0, 0.0])
    s.run(2.0, "idle", "calibrating")
    assert s.stage() == "wait"
    s.run(0.2, "idle")
    assert s.stage() == "takeoff"
    assert s.g.gs["losses"][s.tr.index] == 1


def test_ground_stage_machine_racing_vehicle_is_lost_control_and_margin_holds():
    s = Station("hover")
    s.flying()
    asked = stages.asked_speed(s.g.gp[0], s.g.mission[0])
    assert asked == pytest.approx(0.6)  # its climb: the fastest a hover mission asks
    # within the margin (the controller's own transients): still flying
    s.goal, s.speed = np.array([-1.0, -3.0, 1.0]), asked + 3.5
    s.run(0.5, "offboard")
    assert s.stage() == "mission"
    # faster than asked + 4 m/s, inside the volume: lost control
    s.goal, s.speed = np.array([3.0, -3.0, 1.0]), asked + 5.0
    cmds = s.run(0.3, "offboard")
    assert s.stage() == "lost" and cmds[-1][1][4] == 0.0
    # a circle at 2 m/s asks 2 m/s: 5.5 m/s is within its margin
    c = Station("circle")
    c.g.gp["speed"] = 2.0
    c.flying()
    assert stages.asked_speed(c.g.gp[0], c.g.mission[0]) == pytest.approx(2.0)
    c.goal, c.speed = np.array([-1.0, -3.0, 1.0]), 5.5
    c.run(0.3, "offboard")
    assert c.stage() == "mission"


def test_ground_stage_machine_a_fall_the_fail_safe_made_is_not_lost_control():
    """Its entry gate cut the motors in the air (gate_angle): the vehicle falls faster than any
    task asks plus the margin, but its fail-safe, not the regular controller, flies it; the ground
    station does not judge it lost (it would stay down for good) and takes it off again from the
    floor."""
    s = Station()
    s.flying()
    asked = stages.asked_speed(s.g.gp[0], s.g.mission[0])
    s.goal, s.speed = np.array([-3.0, -3.0, 0.0]), asked + 6.0
    s.run(0.1, "motors_off", "gate_angle")  # in the air, at 6.6 m/s
    assert s.stage() == "mission" and s.g.gs["losses"][s.tr.index] == 0
    cmds = s.run(0.5, "motors_off", "gate_angle")  # on the floor, at rest
    assert s.stage() == "takeoff" and cmds and all(c[4] == 1.0 for _, c in cmds[-5:])
    # the same speed under offboard control is lost control
    s2 = Station()
    s2.flying()
    s2.goal, s2.speed = np.array([-3.0, -3.0, 0.0]), asked + 6.0
    s2.run(0.3, "offboard")
    assert s2.stage() == "lost"


def test_a_vehicle_whose_token_return_was_not_heard_is_met_again_by_its_telemetry():
    """A router restart can lose a token's return: the ground station stops commanding a
    vehicle whose token went, but telemetry still coming a second later means it is there, and
    it is taken over where it is (in the air, or off the floor if it landed)."""
    s = Station()
    s.flying()
    s.g.remove("v01", s.t)
    assert s.run(0.9, "emergency_hover") == []  # telemetry in flight at the loss: not yet
    assert not s.tr.present
    cmds = s.run(0.5, "emergency_hover")
    assert s.g.tracks["v01"].present and s.stage() == "mission" and cmds


def test_a_vehicle_met_on_the_floor_with_its_motors_cut_is_taken_off():
    """Met afresh (a router restart) after its entry gate cut the motors on the floor while the
    station was away: it reports motors_off, not idle, and is taken off like an idle one."""
    s = Station()
    s.run(0.3, "motors_off", "gate_angle")
    assert s.stage() == "takeoff"


def test_a_vehicle_left_on_the_floor_is_reported_once_with_what_it_waits_for():
    """The operator's answer to "why does v01 not take off?": after 10 s on the floor the ground
    station names every condition it waits for, once per stay."""
    s = Station()
    s.seen = False
    s.run(11.0, "idle", "calibrating")
    [(tr, why)] = s.g.stuck(s.t, 10.0)
    assert tr.vid == "v01" and s.stage() == "wait"
    assert "not seen by mocap (0 frames, none yet)" in why and "calibrating" in why, why
    assert "not heard" not in why and "obeys" not in why, why
    assert s.g.stuck(s.t + 5.0, 10.0) == []  # said once
    s.owner = "ground-2"
    s.run(0.1, "idle")
    s.g.remove("v01", s.t)  # its token goes and comes back: a new stay on the floor
    s.g.add("v01", s.t)
    s.run(10.5)
    [(_, why)] = s.g.stuck(s.t, 10.0)
    assert why.startswith(
        "it obeys ground-2, not us, not heard, not seen by mocap (0 frames, none yet)"
    ), why
    s.seen = True
    s.owner = s.g.owner
    s.run(0.3, "idle")
    assert s.stage() == "takeoff" and s.g.stuck(s.t + 20.0, 10.0) == []


def test_ground_stage_machine_does_not_take_over_out_of_the_volume():
    """A vehicle met flying (a restarted ground station) is taken over where it is, unless it is
    outside the arena volume or racing."""
    s = Station()
    s.pos = s.goal = np.array([-4.95, -3.0, 1.0])
    s.run(1.0, "emergency_hover")
    assert s.stage() == "wait"
    s.pos = s.goal = np.array([-4.0, -3.0, 1.0])
    s.run(0.3, "emergency_hover")
    assert s.stage() == "mission"


def test_ground_stage_machine_data_cut_lands_and_flies_again_from_motors_off():
    """`arena inject data-loss v01 --for 8`: the ground station lands v01 and stops commanding
    it; its entry gate cuts the motors on the floor (gate_update_age); once its telemetry is back
    it is taken off again, from motors_off as from idle."""
    s = Station()
    s.flying()
    s.run(1.2)  # telemetry stops: the data channel is lost
    assert s.stage() == "landing"
    s.goal = np.array([-3.0, -3.0, 0.0])
    s.run(3.0)  # landed, 0.5 s at idle under offboard control, then not commanded
    assert s.stage() == "grounded" and s.run(3.0) == []
    # the link is back: it reports motors_off (its gate fired while no update came)
    cmds = s.run(0.3, "motors_off", "gate_update_age")
    assert s.stage() == "takeoff" and cmds and all(c[4] == 1.0 for _, c in cmds)
    # and from idle, as before
    s2 = Station()
    s2.flying()
    s2.run(1.2)
    s2.goal = np.array([-3.0, -3.0, 0.0])
    s2.run(3.0)
    s2.run(1.2, "idle")
    assert s2.stage() == "takeoff"


def test_release_leaves_a_lost_vehicle_with_its_fail_safe():
    gs, mi = stages.GROUND_STATE.new(1), ground.offboard.MISSION.new(1)
    gs["stage"] = stages.LOST
    stages.release(gs[0], mi[0], 5.0, 1.0)
    assert gs["stage"][0] == stages.LOST


# -------------------------------------------------------------------------------- campaigns

NETS = """
name = "nets"
seed = 3
trials = 1
duration = 5.0
lead_time = 0.5
height = 1.0

[[case]]
name = "line into the net"
initial_speed = 2.0

[[case]]
name = "outage near the net"
initial_speed = 4.0
fault = { kind = "mocap_outage", trigger = "x_crosses", at = 3.0 }

[[case]]
name = "hover"
initial_speed = 0.0
fault = { kind = "mocap_outage", trigger = "time", at = 1.0 }
"""


def _rows(text: str) -> dict[str, dict]:
    c = spec.decode(text)
    return {row["case"]: row for row in metrics.trial_rows(runner.run(c))}


def test_a_campaign_case_driven_into_a_net_gets_outcome_net():
    rows = _rows(NETS)
    line, near, hover = rows["line into the net"], rows["outage near the net"], rows["hover"]
    assert line["outcome"] == "net" and line["left_arena"] == 1
    assert near["outcome"] == "net" and near["left_arena"] == 1
    assert near["gate_reason"] == "passed"  # the fault came first, then the net
    assert hover["outcome"] in ("landed", "floor_in_landing") and hover["left_arena"] == 0
    # in open space the same trials fly on through the nets
    open_rows = _rows(NETS.replace("height = 1.0\n", "height = 1.0\nnets = false\n"))
    assert open_rows["line into the net"]["outcome"] == "no_fault"
    assert open_rows["line into the net"]["left_arena"] == 1
    assert open_rows["outage near the net"]["outcome"] in ("landed", "floor_in_landing")
    assert open_rows["outage near the net"]["left_arena"] == 1
    assert open_rows["hover"] == hover  # far from the nets: the same trial
    assert "net" in metrics.OUTCOMES


def test_outcome_net_reaches_trials_csv_and_summary(tmp_path):
    from arena import cli

    f = tmp_path / "nets.toml"
    f.write_text(NETS)
    assert cli.main(["campaign", "run", str(f), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    import csv
    import json

    with open(tmp_path / "o" / "trials.csv", newline="") as fh:
        out = {r["case"]: r["outcome"] for r in csv.DictReader(fh)}
    assert out["line into the net"] == "net" and out["outage near the net"] == "net"
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["nets"] is True and "net" in s["outcomes"]
    assert [k["outcomes"]["net"] for k in s["cases"]] == [1, 1, 0]


def test_a_live_recording_at_a_net_is_outcome_net():
    """A live trial is measured from its truth: positions on the net (the plant stops a caught
    vehicle exactly there), with the lane's offset in y."""
    c = spec.decode(NETS)
    t = runner.trials_of(c)[0]
    n = 300
    rec = np.full((n, sim.NREC), np.nan)
    rec[:, Rec.t] = np.arange(n) * 0.005
    rec[:, Rec.x] = 0.0
    rec[:, Rec.y] = np.minimum(1.5, np.arange(n) * 0.01)  # to y = 3.5 + 1.5 = 5.0
    rec[:, Rec.z] = 1.0
    rec[:, Rec.vx : Rec.vx + 3] = 0.0
    f = metrics.from_recording(t, rec, [], OFFBOARD, math.nan, 1.5, lane_y=3.5)
    assert f.caught and metrics.row(f)["outcome"] == "net"
    f = metrics.from_recording(t, rec, [], OFFBOARD, math.nan, 1.5, lane_y=0.0)
    assert not f.caught and metrics.row(f)["outcome"] == "no_fault"
