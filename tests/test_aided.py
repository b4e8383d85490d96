"""The aided profile (docs/model.md#the-aided-profile): the accelerometer in the plant, the drag
observer, the thrust feedback, the touchdown detector and the learner, each against what it
must do, and the campaign file's profile keys refused when bad."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arena import sim
from arena.campaign import metrics, runner, spec
from channels.args import UsageError
from vehicle import firmware, observer, onboard, plant
from vehicle import hummingbird as hb
from vehicle.config import Firmware, firmware_fields
from vehicle.phases import IDLE, PHASES, REASONS, SOFT_LANDING

DT = hb.DT
G = hb.G
AIDED = firmware_fields(Firmware(), "aided")


# ------------------------------------------------------------------------------ accelerometer


def _plant(z: float = 1.0, **params):
    ps = plant.hover_state(1, z)
    pp = plant.PLANT_PARAMS.new(1, **params)
    return ps, pp


def _step(ps, pp, f, n: int = 1, t: float = 0.0):
    for k in range(n):
        plant.step(ps[0], pp[0], np.full(4, f, dtype=float), t + k * DT, DT)


def test_accelerometer_in_hover_reads_thrust_over_mass():
    ps, pp = _plant()
    _step(ps, pp, hb.MASS * G / 4, 10)
    assert ps["accel"][0] == pytest.approx([0.0, 0.0, G], abs=1e-9)
    assert ps["vel"][0] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)


def test_accelerometer_in_steady_flight_reads_the_rotor_drag():
    """Level, 3 m/s along x, thrust = weight: a^B = (-k_d u, 0, c), not zero laterally."""
    ps, pp = _plant(rotor_drag=0.4)
    ps["vel"][0] = (3.0, 0.0, 0.0)
    _step(ps, pp, hb.MASS * G / 4)
    assert ps["accel"][0] == pytest.approx([-0.4 * 3.0, 0.0, G], rel=1e-3)


def test_accelerometer_in_free_fall_reads_zero_then_the_impact():
    ps, pp = _plant(z=0.5)
    _step(ps, pp, 0.0, 5)
    assert ps["accel"][0] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    while not ps["on_floor"][0]:
        _step(ps, pp, 0.0)
    v = ps["impact_speed"][0]  # the floor stops it within the step: a spike of v / dt
    assert ps["accel"][0][2] == pytest.approx(v / DT + G, rel=0.02)
    _step(ps, pp, 0.0)  # at rest: the floor carries the weight
    assert ps["accel"][0] == pytest.approx([0.0, 0.0, G], abs=1e-9)


def test_accelerometer_bias_and_noise():
    ps, pp = _plant(accel_bias=(0.02, -0.01, 0.03), accel_noise=hb.ACCEL_NOISE_DENSITY)
    gyro_before = ps["rng"][0]
    out = []
    for k in range(4000):
        _step(ps, pp, hb.MASS * G / 4, 1, k * DT)
        out.append(ps["accel"][0].copy())
    out = np.array(out)
    assert out.mean(axis=0) - (0.0, 0.0, G) == pytest.approx((0.02, -0.01, 0.03), abs=0.01)
    assert out[:, 0].std() == pytest.approx(hb.ACCEL_NOISE_DENSITY / math.sqrt(DT), rel=0.1)
    assert ps["rng"][0] == gyro_before  # its own stream: the gyro's draws do not move


# ------------------------------------------------------------------------- campaign helpers

BASE = """
name = "t"
seed = 5
trials = 4
duration = 6.0
lead_time = 0.5
height = 1.0
nets = false
profiles = ["paper", "aided"]
[vehicle]
{vehicle}
[firmware.aided]
{aided}
[[case]]
name = "{name}"
initial_speed = {speed}
fault = {{ kind = "mocap_outage", trigger = "x_crosses", at = 0.0 }}
"""


def _fly(vehicle: str = "", aided: str = "", speed: float = 0.0):
    c = spec.decode(BASE.format(vehicle=vehicle, aided=aided, name="c", speed=speed))
    r = runner.run(c)
    rows = metrics.trial_rows(r)
    return r, rows


def _mean(rows, profile: str, col: str) -> float:
    return float(np.mean([row[col] for row in rows if row["profile"] == profile]))


def _estimate_error_after_hover(r, profile: str) -> float:
    errs = []
    for t in r.trials:
        if t.profile != profile:
            continue
        rec = r.rec[t.index]
        t_end = float(r.batch.sim["t_onset"][t.index]) + 2.0
        j = int(np.nanargmin(np.abs(rec[:, sim.Rec.t] - t_end)))
        errs.append(abs(rec[j, sim.Rec.vx_hat] - rec[j, sim.Rec.vx]))
    return max(errs)


# ------------------------------------------------------------------------- lateral observer


@pytest.mark.parametrize("bias", [0.0, 0.05])
def test_drag_observer_speed_converges_on_a_drag_only_vehicle(bias):
    """Rotor drag only: (20) does not know it and its speed estimate drifts off; the aided one,
    fed the drag the accelerometer measures, stays within 0.05 m/s (+ b / k_d unlearnt)."""
    r, _ = _fly(
        vehicle=f"rotor_drag = 0.4467\naccel_bias = [{bias}, {bias}, {bias}]",
        aided="learning = false",
        speed=4.0,
    )
    assert _estimate_error_after_hover(r, "paper") > 0.3
    assert _estimate_error_after_hover(r, "aided") < 0.05 + bias / 0.4467


# --------------------------------------------------------------------------- thrust feedback


def test_one_percent_thrust_error_climbs_on_paper_and_holds_on_aided():
    """+1 % on every rotor: (30) climbs 1/2 g 0.01 (2 s)^2 = 0.2 m; the aided hover holds."""
    _, rows = _fly(
        vehicle="thrust_factor_offset = [0.01, 0.01, 0.01, 0.01]", aided="learning = false"
    )
    assert _mean(rows, "paper", "climb_in_hover") == pytest.approx(0.5 * G * 0.01 * 4.0, rel=0.1)
    for row in rows:
        if row["profile"] == "aided":
            assert abs(row["climb_in_hover"]) <= 0.05


# ---------------------------------------------------------------------- touchdown detection


def _descending(z: float, vz: float, **aided):
    """One aided vehicle in its soft landing at height z, descending at vz (level)."""
    params = dict(AIDED, **aided)
    fw, fp = firmware.new(1, flying=True, **params)
    ps, pp = _plant(z)
    ps["vel"][0] = (0.0, 0.0, vz)
    fw["pos_hat"][0] = (0.0, 0.0, z)
    fw["v_hat"][0] = (0.0, 0.0, vz)
    fw["z_meas"][0] = z
    fw["c_model"][0] = G
    fw["td_az"][0] = G
    fw["phase"][0] = SOFT_LANDING
    from vehicle import landing

    landing.start(fw[0], fp[0], 0.0)
    return fw, fp, ps, pp


def _run(fw, fp, ps, pp, seconds: float, kick_at: float | None = None, kick: float = 0.0):
    """Step the vehicle (no commands: the fault holds); return the phase log and when the plant
    touched the floor."""
    for k in range(int(seconds / DT)):
        t = k * DT
        onboard.cycle(fw[0], fp[0], ps[0], pp[0], t)
        if kick_at is not None and abs(t - kick_at) < DT / 2:
            # a bump within this step: a shove upwards, felt by the accelerometer (level)
            ps["vel"][0][2] += kick
            ps["accel"][0][2] += kick / DT
        if fw["phase"][0] == IDLE:
            break
    log = [
        (round(t, 3), PHASES[a], PHASES[b], REASONS[r])
        for t, a, b, r in firmware.transitions(fw[0])
    ]
    return log, float(ps["impact_t"][0])


TOUCHDOWNS = {
    # name: (height, speed, kick at, kick, deadline, expected reason, on the floor first)
    "soft touch at 0.1 m/s": (0.05, -0.1, None, 0.0, None, "touchdown", True),
    "hard impact at 2 m/s": (0.1, -2.0, None, 0.0, None, "touchdown", True),
    "a bump in flight does not count": (1.2, -0.5, 0.5, 0.6, None, "touchdown", True),
    "never reaches the floor: timeout": (6.0, 0.0, None, 0.0, 1.0, "landing_timeout", False),
}


@pytest.mark.parametrize("name", list(TOUCHDOWNS))
def test_touchdown_detection(name):
    z, vz, kick_at, kick, deadline, reason, floor_first = TOUCHDOWNS[name]
    fw, fp, ps, pp = _descending(z, vz)
    if deadline is not None:
        fw["landing_deadline"][0] = deadline
    log, t_floor = _run(fw, fp, ps, pp, 12.0, kick_at, kick)
    assert [x[1:] for x in log] == [("soft_landing", "idle", reason)]
    t_idle = log[0][0]
    if floor_first:
        # the motors stop only once it is on the floor, within the support window and a bit
        assert t_floor <= t_idle <= t_floor + AIDED["touchdown_still"] + 0.15
        if kick_at is not None:
            assert t_floor > kick_at + 0.5  # the bump was not taken for the floor
    else:
        assert math.isnan(t_floor) and t_idle == pytest.approx(deadline, abs=2 * DT)


# ---------------------------------------------------------------------------------- learner


def _learn(vehicle: str, mission: str = "circle", seconds: float = runner.LEARNING_FLIGHT):
    """One aided vehicle flown ``seconds`` under mocap with the learner on; its firmware record."""
    c = spec.decode(BASE.format(vehicle=vehicle, aided="", name="c", speed=0.0))
    c = spec.msgspec.structs.replace(c, profiles=["aided"], trials=1)
    b, _ = runner.build(c)
    if mission == "circle":
        return b.fw[0], b.fp[0]
    # hover only: the same set-up as runner.learning_flight without the circle
    lf = sim.new_batch(1, seeds=7)
    for name in ("pp", "fp", "mp", "op", "link_cmd", "link_data", "link_mocap"):
        getattr(lf, name)[:] = getattr(b, name)[:1]
    lf.mission["p0"][0] = (0.0, 0.0, 1.0)
    sim.prepare(lf)
    sim.run(lf, seconds)
    return lf.fw[0], lf.fp[0]


LEARN_VEHICLE = """
rotor_drag = 0.6
thrust_factor_offset = [0.03, 0.03, 0.03, 0.03]
accel_bias = [0.05, -0.03, 0.04]
accel_noise = 0.003924
mocap_pos_noise = 0.0001
mocap_att_noise_deg = 0.1
"""


def test_learner_recovers_drag_thrust_factor_and_biases_from_20_s_of_circles():
    fw, fp = _learn(LEARN_VEHICLE)
    assert observer.drag_used(fw, fp) == pytest.approx(0.6, rel=0.05)
    assert fw["kd_ok"] and fw["off_ok"]
    assert fw["kd_hat"] == pytest.approx(0.6, rel=0.05)  # the prior was 0.447
    assert fw["accel_bias_hat"] == pytest.approx([0.05, -0.03, 0.04], abs=0.01)
    assert fw["dgamma_hat"] == pytest.approx(0.03, abs=0.005)


def test_learner_refuses_the_drag_from_hover_only():
    """Hover does not excite the drag term: k_d keeps its prior and is not used; the biases,
    which hover does show, are learnt."""
    fw, fp = _learn(LEARN_VEHICLE, mission="hover")
    assert not fw["kd_ok"] and not fw["off_ok"]
    assert fw["n_learnt"] > 150  # it did see the data
    assert observer.drag_used(fw, fp) == hb.ROTOR_DRAG  # and keeps the assumed k_d
    assert fw["accel_bias_hat"] == pytest.approx([0.05, -0.03, 0.04], abs=0.01)


# ------------------------------------------------------------------------- the campaign file


@pytest.mark.parametrize(
    "text, where",
    [
        ('[firmware]\nprofile = "turbo"', "$.firmware.profile"),
        ("[firmware.aided]\ndescent_rate = 0.0", "$.firmware.aided.descent_rate"),
        ("[firmware.aided]\nwarp = 1", "$.firmware.aided"),
        ('profiles = ["paper", "ludicrous"]', "$.profiles"),
    ],
)
def test_bad_profile_parameters_are_refused_in_one_line(text, where):
    doc = 'name = "t"\nseed = 1\n' + text + '\n[[case]]\nname = "h"\ninitial_speed = 0.0\n'
    if text.startswith("profiles"):
        doc = 'name = "t"\nseed = 1\n' + text + '\n[[case]]\nname = "h"\ninitial_speed = 0.0\n'
    with pytest.raises(UsageError) as e:
        spec.decode(doc, "x.toml")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("x.toml: ") and where in msg


def test_a_case_override_is_checked_with_its_path():
    doc = (
        'name = "t"\nseed = 1\n[[case]]\nname = "h"\ninitial_speed = 0.0\n'
        "firmware = { aided = { drag_error = 20.0 } }\n"
    )
    with pytest.raises(UsageError, match=r"\$\.case\[0\]\.firmware\.aided\.drag_error"):
        spec.decode(doc, "x.toml")


def test_both_profiles_fly_the_same_vehicles_and_the_paper_rows_are_the_paper_campaigns():
    """A two-profile run's paper trials are the paper-only run's, value for value."""
    text = BASE.format(
        vehicle="rotor_drag = 0.4467\ngyro_bias_sigma = 0.005", aided="", name="c", speed=2.0
    )
    both = metrics.trial_rows(runner.run(spec.decode(text)))
    paper = metrics.trial_rows(
        runner.run(spec.decode(text.replace('profiles = ["paper", "aided"]', "")))
    )
    mine = [r for r in both if r["profile"] == "paper"]
    assert len(mine) == len(paper) == 4
    for a, b in zip(mine, paper, strict=True):
        assert {k: a[k] for k in metrics.NAMES} == pytest.approx(
            {k: b[k] for k in metrics.NAMES}, nan_ok=True
        )
    assert metrics.names_of(paper) == metrics.NAMES  # a paper-only file keeps its columns
    assert "profile" in metrics.names_of(both)
