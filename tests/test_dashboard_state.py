"""The dashboard's pure state (dashboard/state.py) with synthetic time: no browser, no Zenoh."""

from __future__ import annotations

import math

import numpy as np
import pytest

from channels import faults
from channels.messages import Telemetry, Transition, Truth
from dashboard import panels
from dashboard import state as st


def tel(vid="v01", phase="offboard", seq=0, t=0.0, x=0.0, y=0.0, z=1.0, transitions=(), **kw):
    base = dict(
        seq=seq,
        id=vid,
        t=t,
        phase=phase,
        reason=kw.pop("reason", "none"),
        x=x,
        y=y,
        z=z,
        vx=0.0,
        vy=0.0,
        vz=0.0,
        phi=0.0,
        theta=0.0,
        psi=0.0,
        cmd_age=0.01,
        update_age=0.05,
        mocap_ok=True,
        rejected_cmd=0,
        rejected_update=0,
        rejected_decode=0,
        stale_cmd=0,
        steps=0,
        late_steps=0,
        transitions=list(transitions),
    )
    base.update(kw)
    return Telemetry(**base)


def truth(seq=0, t=0.0, x=0.0, y=0.0, z=1.0, q=(1.0, 0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0)):
    return Truth(
        seq=seq, t=t, x=x, y=y, z=z, qw=q[0], qx=q[1], qy=q[2], qz=q[3], vx=v[0], vy=v[1], vz=v[2]
    )


def test_phase_colors_are_the_issue_palette():
    assert st.phase_color_name("offboard") == "blue"
    assert st.phase_color_name("emergency_hover") == "red"
    assert st.phase_color_name("crash_landing") == "green"
    assert st.phase_color_name("idle") == "grey"
    assert st.phase_color_name("motors_off") == "black"
    r, g, b = st.phase_color("offboard")
    assert b > r and b > g
    r, g, b = st.phase_color("emergency_hover")
    assert r > 200 and g < 80 and b < 80
    r, g, b = st.phase_color("crash_landing")
    assert g > r and g > b
    assert st.phase_color("motors_off") == (10, 10, 10)
    assert st.phase_color_name("soft_landing") == "teal"  # the aided profile's landing
    assert set(st.PHASE_COLORS) == set(st.PHASES)
    assert st.phase_color("nonsense") == st.UNKNOWN_COLOR


def test_trail_keeps_the_last_seconds_and_colors_by_phase():
    tr = st.Trail(horizon=2.5, min_dt=0.1)
    for k in range(50):  # 5 s at 10 Hz: offboard, then emergency from 3 s
        t = 0.1 * k
        tr.push(t, (t, 0.0, 1.0), "offboard" if t < 3.0 else "emergency_hover")
    t, p, ph = tr.samples()
    assert t[-1] == pytest.approx(4.9)
    assert t[0] >= 4.9 - 2.5 - 1e-9 and t[0] < 2.6
    assert np.all(np.diff(t) > 0)
    pts, cols = tr.segments()
    assert pts.shape == (len(p) - 1, 2, 3) and cols.shape == pts.shape
    assert np.allclose(pts[1:, 0], pts[:-1, 1])  # a connected polyline
    assert tuple(cols[-1, 0]) == st.phase_color("emergency_hover")
    assert tuple(cols[0, 0]) == st.phase_color("offboard")  # 2.4 s .. 2.5 s
    assert tr.capacity >= len(tr)


def test_trail_rate_limit_and_phase_change_sample():
    tr = st.Trail(horizon=4.0, min_dt=0.05)
    assert tr.push(0.0, (0, 0, 0), "offboard")
    assert not tr.push(0.01, (0, 0, 0), "offboard")  # too soon
    assert tr.push(0.02, (0, 0, 0), "emergency_hover")  # a phase change is always kept
    v = tr.version
    tr.push(-5.0, (0, 0, 0), "offboard")  # time went backwards: restart
    assert len(tr) == 1 and tr.version > v
    assert tr.segments()[0].shape == (0, 2, 3)


def test_trail_ring_wraps_without_growing():
    tr = st.Trail(horizon=1.0, min_dt=0.01)
    for k in range(10_000):
        tr.push(k * 0.01, (k, 0, 0), "offboard")
    assert len(tr) == tr.capacity
    t, p, _ = tr.samples()
    assert p[-1, 0] == 9999 and t[0] >= t[-1] - 1.0


def test_plot_buffer_holds_truth_and_estimate():
    pb = st.PlotBuffer(horizon=1.0, min_dt=0.1)
    for k in range(30):
        pb.update(k * 0.05, speed_truth=1.0, roll_truth=2.0)
        pb.update(k * 0.05, speed_est=1.5, pitch_est=-3.0)
    t, sp_t, sp_e, r_t, r_e, p_t, p_e = pb.arrays()
    assert t[-1] == 0.0 and t[0] >= -1.0 - 1e-9
    assert np.all(sp_t == 1.0) and np.all(sp_e[1:] == 1.5)
    assert np.all(np.isnan(r_e)) and np.all(p_e[1:] == -3.0)
    assert len(t) <= pb.capacity
    with pytest.raises(KeyError):
        pb.update(2.0, bogus=1.0)


def test_quaternion_euler_round_trip_matches_the_paper_convention():
    from vehicle.rotation import euler_to_quat as fw_euler_to_quat

    for phi, theta, psi in [(0.1, -0.2, 0.3), (-0.5, 0.4, 2.5), (0.0, 0.0, -3.0)]:
        q = st.roll_pitch_yaw_to_quat(phi, theta, psi)
        assert np.allclose(q, fw_euler_to_quat(psi, theta, phi))
        assert np.allclose(st.quat_to_roll_pitch_yaw(*q), (phi, theta, psi))


def test_fleet_rows_banner_and_stale():
    fleet = st.FleetState()
    fleet.on_telemetry(tel("v02", "offboard"), now=0.0)
    fleet.on_telemetry(tel("v01", "offboard"), now=0.0)
    fleet.on_truth("v01", truth(z=2.5, v=(3.0, 4.0, 0.0)), now=0.0)
    assert fleet.ids() == ["v01", "v02"]
    assert fleet.banner(0.0) is None
    r = fleet.row("v01", 0.5)
    assert r["phase"] == "offboard" and r["color"] == "blue" and not r["stale"]
    assert r["speed"] == pytest.approx(5.0) and r["height"] == pytest.approx(2.5)
    assert r["cmd_age"] == pytest.approx(0.01) and r["mocap_ok"] is True

    fleet.on_telemetry(
        tel("v02", "emergency_hover", seq=1, reason="mocap_lost", mocap_ok=False), now=1.0
    )
    text = fleet.banner(1.0)
    assert text and "v02" in text and "emergency hover" in text and "mocap_lost" in text
    assert fleet.emergencies() == ["v02"]
    assert fleet.row("v02", 1.0)["color"] == "red"
    assert fleet.row("v02", 1.0)["mocap_ok"] is False

    for phase in ("crash_landing", "motors_off"):
        fleet.on_telemetry(tel("v02", phase, seq=2), now=1.5)
        assert fleet.banner(1.5) is not None
    fleet.on_telemetry(tel("v02", "idle", seq=3), now=2.0)  # landed: grey, no banner
    assert fleet.banner(2.0) is None and fleet.row("v02", 2.0)["color"] == "grey"
    assert fleet.row("v01", 5.0)["stale"]  # no telemetry for 5 s


def test_fleet_merges_transition_logs_and_ignores_old_samples():
    fleet = st.FleetState()
    a = Transition(t=1.0, src="offboard", dst="emergency_hover", reason="mocap_lost")
    b = Transition(t=3.0, src="emergency_hover", dst="crash_landing", reason="hover_elapsed")
    fleet.on_telemetry(tel(seq=5, t=1.1, phase="emergency_hover", transitions=[a]), now=0.0)
    fleet.on_telemetry(tel(seq=6, t=3.1, phase="crash_landing", transitions=[a, b]), now=0.1)
    fleet.on_telemetry(tel(seq=7, t=3.2, phase="crash_landing", transitions=[b]), now=0.2)
    v = fleet.vehicles["v01"]
    assert [x.dst for x in v.transitions] == ["emergency_hover", "crash_landing"]
    fleet.on_telemetry(tel(seq=3, t=3.3, phase="offboard"), now=0.3)  # older seq, reordered
    assert v.phase == "crash_landing"


def test_trail_follows_estimate_without_truth():
    fleet = st.FleetState()
    for k in range(10):
        fleet.on_telemetry(tel(seq=k, x=0.1 * k), now=0.1 * k)
    assert len(fleet.vehicles["v01"].trail) == 10
    assert fleet.vehicles["v01"].position() == pytest.approx((0.9, 0.0, 1.0))


def test_event_log_records_every_source_once():
    log = st.EventLog()
    f = faults.make_fault("occlusion", "v01", 2.0, source="dashboard")
    assert log.add_event(f)
    assert not log.add_event(f)  # our own injection coming back on the fault keys
    g = faults.make_fault("mocap_outage", source="cli")
    assert log.add_event(g)
    c = faults.make_clear(target="v01", source="campaign")
    assert log.add_event(c) and not log.add_event(c)
    lines = log.lines()
    assert len(lines) == 3
    assert "[campaign] clear" in lines[0] and "v01" in lines[0]
    assert "[cli] inject mocap_outage all" in lines[1]
    assert "[dashboard] inject occlusion v01 for 2 s" in lines[2]
    assert lines[2][:2].isdigit() and lines[2][2] == ":"  # starts with the time
    log.add_event(faults.make_clear(source="cli"))
    assert log.lines(1)[0].endswith("[cli] clear all")
    lat = faults.make_fault("latency", "v02", delay=0.05, source="test")
    log.add_event(lat)
    assert "50 ms" in log.lines(1)[0]


def test_event_log_is_bounded():
    log = st.EventLog(maxlen=10)
    for _ in range(100):
        log.add_event(faults.make_fault("kill", "v01", source="test"))
    assert len(log.entries) == 10 and len(log.lines(100)) == 10


def test_formatting():
    assert st.fmt_age(math.inf) == "never"
    assert st.fmt_age(0.0123) == "12 ms"
    assert st.fmt_age(2.34) == "2.3 s"
    assert st.fmt_age(math.nan) == "–"
    assert st.fmt_num(1.234, " m") == "1.23 m"


def test_fleet_html_exposes_phase_and_color_per_row():
    fleet = st.FleetState()
    fleet.on_telemetry(tel("v01", "offboard"), now=0.0)
    fleet.on_telemetry(tel("v02", "emergency_hover", mocap_ok=False), now=0.0)
    h = panels.fleet_html(fleet.rows(0.1))
    assert 'data-vehicle="v01" data-phase="offboard" data-color="blue"' in h
    assert 'data-vehicle="v02" data-phase="emergency_hover" data-color="red"' in h
    assert "LOST" in h
    b = panels.banner_html(fleet.banner(0.1), 2, 1)
    assert 'data-banner="emergency"' in b and "EMERGENCY" in b
    assert 'data-banner="ok"' in panels.banner_html(None, 2, 0)
    assert "&lt;b&gt;" in panels.log_html(["<b>"])  # escaped


def test_recent_emergency_holds_an_amber_banner():
    fleet = st.FleetState()
    fleet.on_telemetry(tel("v01", "emergency_hover", seq=1), now=10.0)
    fleet.on_telemetry(tel("v01", "offboard", seq=2), now=10.2)
    assert fleet.banner(10.2) is None
    assert fleet.recent_emergencies(12.0) == ["v01"]
    assert fleet.recent_emergencies(16.0) == []
    b = panels.banner_html(None, 1, 0, fleet.recent_emergencies(12.0))
    assert 'data-banner="recent"' in b and "v01" in b


def flying_pair() -> st.FleetState:
    """v01 and v02 flying under offboard control, both with liveliness tokens."""
    fleet = st.FleetState()
    for k, vid in enumerate(("v01", "v02")):
        fleet.on_alive(vid, True, now=0.0)
        for j in range(5):
            fleet.on_telemetry(tel(vid, "offboard", seq=j, t=0.1 * j, x=k), now=0.1 * j)
            fleet.on_truth(vid, truth(seq=j, x=k + 0.01 * j, z=1.5), now=0.1 * j)
    return fleet


def test_a_vehicle_whose_token_goes_is_lost_not_frozen():
    fleet = flying_pair()
    v = fleet.vehicles["v02"]
    assert not v.lost and len(v.trail) > 1
    fleet.on_alive("v02", False, now=1.0)  # killed: its liveliness token is gone
    assert v.lost and fleet.lost() == ["v02"]
    r = fleet.row("v02", 3.5)
    assert r["phase"] == "lost" and r["color"] == "lost" and r["lost"]
    assert r["lost_for"] == pytest.approx(2.5) and r["last_phase"] == "offboard"
    assert ("v02", "lost") in fleet.phases()  # a change of phase: the panels refresh at once
    assert len(v.trail) == 0  # no frozen trail
    assert v.position() == pytest.approx((1.04, 0.0, 1.5))  # where it was last: the marker
    assert fleet.emergencies() == [] and fleet.banner(3.5) is None
    text = fleet.lost_banner(3.5)
    assert text.startswith("VEHICLE LOST") and "v02 gone 2.5 s" in text
    assert "last offboard at 1.5 m" in text
    # stale telemetry and truth still in flight do not bring it back or grow a trail
    fleet.on_telemetry(tel("v02", "offboard", seq=9, t=1.0), now=1.1)
    fleet.on_truth("v02", truth(seq=9), now=1.1)
    assert v.lost and fleet.row("v02", 1.2)["phase"] == "lost" and len(v.trail) == 0
    # the other vehicle is untouched
    assert fleet.row("v01", 1.2)["phase"] == "offboard" and not fleet.row("v01", 1.2)["lost"]

    h = panels.fleet_html(fleet.rows(3.5))
    row = h[h.index('data-vehicle="v02"') :].split("</tr>")[0]
    assert 'data-phase="lost" data-color="lost"' in row and 'data-lost="1"' in row
    assert "LOST 2.5 s (was offboard)" in row and ">offboard<" not in row
    assert st.phase_color("lost") == st.LOST_COLOR and panels._hex(st.LOST_COLOR) in row
    b = panels.banner_html(None, 2, 0, None, text, 1)
    assert 'data-banner="lost"' in b and 'data-lost="1"' in b and "v02 gone" in b
    both = panels.banner_html("EMERGENCY — v01: emergency hover", 2, 1, None, text, 1)
    assert 'data-banner="emergency"' in both and "VEHICLE LOST" in both


def test_a_lost_vehicle_comes_back_afresh_when_its_token_does():
    fleet = flying_pair()
    v = fleet.vehicles["v02"]
    fleet.on_alive("v02", False, now=1.0)
    fleet.on_alive("v02", True, now=5.0)  # powered on again (a cleared kill, a restart)
    assert not v.lost and v.lives == 2 and fleet.lost() == []
    assert v.telemetry is None and v.position() is None  # nothing to draw until it reports
    assert fleet.row("v02", 5.1)["phase"] == "unknown" and not fleet.row("v02", 5.1)["stale"]
    assert fleet.row("v02", 6.5)["stale"]  # and flagged if its telemetry does not follow
    # its new life's telemetry is taken even with a restarted sequence number and clock
    fleet.on_telemetry(tel("v02", "idle", seq=0, t=0.0, z=0.0, reason="calibrating"), now=6.6)
    r = fleet.row("v02", 6.6)
    assert r["phase"] == "idle" and r["color"] == "grey" and not r["lost"] and not r["stale"]
    fleet.on_truth("v02", truth(seq=0, z=0.0), now=6.6)
    fleet.on_truth("v02", truth(seq=1, z=0.1), now=6.7)
    assert len(v.trail) == 2 and fleet.lost_banner(6.7) is None


def test_stopped_telemetry_with_a_live_token_is_stale_not_lost():
    fleet = flying_pair()  # e.g. a data-link cut: the vehicle flies on, its telemetry stops
    r = fleet.row("v01", 5.0)
    assert r["stale"] and not r["lost"] and r["phase"] == "offboard"
    assert "(no telemetry)" in panels.fleet_html([r])


def test_liveliness_before_telemetry_is_remembered():
    fleet = st.FleetState()
    fleet.on_alive("v03", True, now=0.0)
    fleet.on_alive("v04", True, now=0.0)
    fleet.on_alive("v04", False, now=0.5)
    assert fleet.ids() == []  # a token alone draws nothing
    fleet.on_telemetry(tel("v03", "offboard"), now=1.0)
    fleet.on_telemetry(tel("v04", "offboard"), now=1.0)  # late in flight: v04 is already gone
    assert fleet.vehicles["v03"].token is True and not fleet.vehicles["v03"].lost
    assert fleet.vehicles["v04"].lost and fleet.row("v04", 1.0)["phase"] == "lost"


def test_scene_draws_a_lost_vehicle_as_a_labelled_marker_and_back():
    """The real viser scene (no browser): a lost vehicle leaves the live mesh and its trail for the
    translucent marker, labelled "<id> LOST"; it returns to the live mesh when it reports again.
    The nodes are never removed and re-added meanwhile (a click in flight would be cancelled):
    their spare instances wait below the floor."""
    import viser

    from dashboard.scene import PARKED, ArenaScene

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = ArenaScene(server)
        fleet = flying_pair()
        scene.update(fleet, 0.5)
        body, ghost = scene._body, scene._ghost
        assert scene.ids == ["v01", "v02"] and scene.lost_ids == []
        assert scene._lost is None and len(body.batched_positions) == 8  # room for 8
        assert np.allclose(body.batched_positions[2:], PARKED)
        fleet.on_alive("v02", False, now=1.0)
        scene.update(fleet, 1.0, trails=False)  # at once, not at the next trail tick
        assert scene.ids == ["v01"] and scene.lost_ids == ["v02"]
        assert np.allclose(body.batched_positions[1:], PARKED)  # v02 left the live mesh
        lost = scene._lost
        assert np.allclose(lost.batched_positions[0], [1.04, 0.0, 1.5], atol=1e-5)
        assert tuple(lost.batched_colors[0]) == st.LOST_COLOR
        assert scene._labels["v02"].text == "v02 LOST" and scene._labels["v01"].text == "v01"
        trail_pts = np.asarray(scene._trail.points)
        assert not np.any(np.isclose(trail_pts[..., 0], 1.04))  # v02's trail is gone
        fleet.on_alive("v01", False, now=1.2)  # every vehicle lost: the live mesh all parked
        scene.update(fleet, 1.2)
        assert scene.ids == [] and scene._trail is None
        assert np.allclose(body.batched_positions, PARKED)
        assert scene.lost_ids == ["v01", "v02"]
        fleet.on_alive("v02", True, now=2.0)
        scene.update(fleet, 2.0)
        assert scene.lost_ids == ["v01"] and "v02" not in scene._labels  # nothing to draw yet
        fleet.on_telemetry(tel("v02", "idle", seq=0, t=0.0, z=0.0), now=2.1)
        fleet.on_truth("v02", truth(seq=0, x=2.0, z=0.0), now=2.1)
        scene.update(fleet, 2.1)
        assert scene.ids == ["v02"] and scene._labels["v02"].text == "v02"
        assert np.allclose(body.batched_positions[0], [2.0, 0.0, 0.0])
        assert tuple(body.batched_colors[0]) == st.phase_color("idle")
        # the same nodes all along
        assert scene._body is body and scene._ghost is ghost and scene._lost is lost
    finally:
        server.stop()


def test_a_click_is_picked_from_its_ray_nearest_the_camera():
    """Server-side picking (dashboard.scene.pick): the vehicle nearest the ray within reach."""
    from dashboard.scene import CAMERA_POSITION, pick

    ids = ["v01", "v02", "v03"]
    pos = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0], [4.0, 0.0, 1.0]])
    cam = np.array(CAMERA_POSITION)
    for i, vid in enumerate(ids):
        assert pick(cam, pos[i] - cam, ids, pos) == vid
    near = pos[0] + np.array([0.0, 0.0, 0.5])  # half a metre above v01: still v01
    assert pick(cam, near - cam, ids, pos) == "v01"
    assert pick(cam, np.array([-3.0, 4.0, 0.0]) - cam, ids, pos) is None  # empty floor
    # two on one line of sight: the nearer to the camera
    o = np.array([-10.0, 0.0, 1.0])
    assert pick(o, (1.0, 0.0, 0.0), ids, pos) == "v01"
    assert pick(o, (-1.0, 0.0, 0.0), ids, pos) is None  # behind the camera
    assert pick(o, (1.0, 0.0, 0.0), [], np.zeros((0, 3))) is None


def test_a_click_on_the_fleet_mesh_without_an_instance_is_picked_from_its_ray():
    """viser 1.1.1's client sends a node click with no instance index when its hover outline
    (left at the last hovered pose) is the nearest hit: the click still selects the vehicle its
    ray passes, and one with an instance index selects that instance's vehicle."""
    from types import SimpleNamespace

    import viser

    from dashboard.scene import ArenaScene

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    chosen = []
    try:
        scene = ArenaScene(server, on_select=chosen.append)
        scene.update(flying_pair(), 0.5)
        [entry] = scene._body._impl.click_cb
        v02 = np.asarray(scene._drawn_pos[scene._drawn_ids.index("v02")], dtype=float)
        above = tuple(v02 + (0.0, 0.0, 5.0))  # looking straight down on v02
        ev = SimpleNamespace(instance_index=None, ray_origin=above, ray_direction=(0, 0, -1.0))
        entry.callback(ev)
        assert chosen == ["v02"]
        entry.callback(SimpleNamespace(instance_index=0, ray_origin=None, ray_direction=None))
        assert chosen == ["v02", "v01"]
        away = SimpleNamespace(instance_index=None, ray_origin=above, ray_direction=(0, 0, 1.0))
        entry.callback(away)  # a ray that passes no vehicle selects nothing
        assert chosen == ["v02", "v01"]
    finally:
        server.stop()
