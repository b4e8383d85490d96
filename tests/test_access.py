"""A shared arena that stays safe: authenticated roles, the router's access control, one owner
per vehicle, unique identities, and an `arena up` that heals itself.

Real processes and a real router on loopback, each test on its own port with its own state
directory (credentials), as tests/live_helpers.LiveArena runs them (marked ``live``); the access
rules themselves without processes (fast).
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import time

import msgspec
import pytest
import zenoh

from arena.launcher import ARENA
from channels import access, credentials, faults, keys
from channels import messages as msg
from channels import session as zs
from tests.live_helpers import ROOT, LiveArena, free_port, wait_for
from vehicle.phases import PHASES

TAKEOFF = 60.0  # s allowed for start-up, calibration and the climb


@pytest.fixture
def arena(tmp_path):
    from arena import ground, vehicle_process
    from mocap import service

    vehicle_process.warm_up()
    ground.warm_up()
    f = service.Subjects()
    service.measure_all(f.ms, f.mp, f.pos, f.quat, f.have, f.out, f.seen)
    a = LiveArena(tmp_path)
    try:
        yield a
    finally:
        a.close()


def _fly(a: LiveArena, n: int, **kw) -> list[str]:
    ids = a.start_fleet(n, "hover", **kw)
    a.wait(lambda: a.all_flying(ids), TAKEOFF, f"{ids} flying under offboard control")
    return ids


def _cmd(seq: int, c: float, lease: int = 0, **kw) -> bytes:
    fields = dict(p=0.0, q=0.0, r=0.0, mocap_ok=True) | kw
    return msg.encode(msg.Command(seq=seq, c=c, lease=lease, **fields))


def _one_line_exit_2(p: subprocess.CompletedProcess, *words: str) -> str:
    err = p.stderr.strip()
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert err.count("\n") == 0, err
    for w in words:
        assert w in err, err
    return err


def _run(a: LiveArena, *args: str) -> subprocess.CompletedProcess:
    argv = [*ARENA, *args, "--connect", a.endpoint, "--arena", a.arena]
    return subprocess.run(argv, cwd=ROOT, env=a.env, capture_output=True, text=True, timeout=90)


# ------------------------------------------------------------------------------- no processes


def test_the_rules_follow_the_key_schema(tmp_path):
    """Each role's rules name the keys its processes use, and nothing lets one role write where
    another writes: only ground stations command, only operators inject faults, a vehicle host
    publishes its own vehicles' telemetry only, and no role but the campaign's reaches into a
    campaign arena."""
    store = credentials.ensure(tmp_path, hosts=[["v01", "v02"]])
    acl = access.router_acl(store)
    assert acl["enabled"] and acl["default_permission"] == "deny"

    def may_put(user: str, key: str) -> bool:
        rules = access.permissions(store.users[user])
        wanted = zenoh.KeyExpr(key)

        def hits(r):
            return (
                "put" in r.messages
                and "ingress" in r.flows
                and any(zenoh.KeyExpr(access.every_arena(k)).includes(wanted) for k in r.key_exprs)
            )

        return any(hits(r) for r in rules if r.permission == "allow") and not any(
            hits(r) for r in rules if r.permission == "deny"
        )

    cmd, tel = keys.cmd("fma", "v01"), keys.telemetry("fma", "v01")
    assert may_put("ground", cmd) and not may_put("operator", cmd)
    assert not may_put("observer", cmd) and not may_put("vehicle-v02", cmd)
    assert may_put("vehicles-v01-v02", tel) and may_put("vehicle-v01", tel)
    assert not may_put("vehicle-v02", tel) and not may_put("ground", tel)
    bcmd, btel = keys.batch("fma", "v01", "cmd"), keys.batch("fma", "v01", "telemetry")
    assert may_put("ground", bcmd) and not may_put("vehicle-v01", bcmd)
    assert not may_put("operator", bcmd) and not may_put("observer", bcmd)
    assert may_put("vehicles-v01-v02", btel) and not may_put("vehicle-v02", btel)
    assert not may_put("ground", btel) and not may_put("operator", btel)
    fault = keys.fault("fma", "kill", "v01")
    assert may_put("operator", fault) and not may_put("observer", fault)
    assert not may_put("ground", fault) and not may_put("vehicle-v01", fault)
    inside = keys.cmd("campaign-a1b2c3", "c00v01")
    assert may_put("campaign", inside) and not may_put("ground", inside)
    assert not may_put("campaign", cmd)


def test_credentials_are_private_and_kept(tmp_path):
    store = credentials.ensure(tmp_path / "state")
    for f in (store.users_json, store.dictionary):
        assert f.stat().st_mode & 0o077 == 0, f  # owner only
    again = credentials.ensure(tmp_path / "state")
    assert again.users == store.users  # created once, found again
    line = next(iter(store.dictionary.read_text().splitlines()))
    user, password = line.split(":", 1)
    assert store.users[user].password == password


# ---------------------------------------------------------------------------------- processes


@pytest.mark.live
def test_an_intruder_cannot_open_a_session(arena):
    arena.start_router()
    with pytest.raises(zenoh.ZError):
        zs.open_session(connect=[arena.endpoint], timeout_ms=1500)
    wrong = credentials.Credential("ground", "not-the-password", "ground")
    with pytest.raises(zenoh.ZError):
        zs.open_session(connect=[arena.endpoint], timeout_ms=1500, credential=wrong)
    p = subprocess.run(
        [*ARENA, "status", "--connect", arena.endpoint, "--insecure"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 1 and "credentials" in p.stderr, p.stderr
    s = arena.session_as("observer")  # a user of the arena gets in
    assert len(s.info.routers_zid()) == 1


@pytest.mark.live
def test_non_owners_cannot_fly_lock_out_or_kill_a_vehicle(arena):
    """The thrust attack and the poisoned sequence numbers, from an observer, another vehicle's
    credential and a valid ground credential that is not the vehicle's owner: the vehicles stay
    in offboard flight at their height, and what reached them was refused and counted."""
    ids = _fly(arena, 2)
    observer = arena.session_as("observer")
    other_vehicle = arena.session_as("vehicle", ["v02"])
    rogue = arena.session_as("ground")  # a ground credential, not the vehicles' owner
    arena.run_on(ids, 1.0, "1 s of hover")
    t0 = {v: arena.clock(v) for v in ids}
    key, bkey = keys.cmd(arena.arena, "v01"), keys.batch(arena.arena, "v01", "cmd")
    for i in range(200):  # 1 s of full thrust with "newer" sequence numbers than anyone's
        row = (2**62 + i, 13.81, 0.0, 0.0, 0.0, True)  # and the same as a ground station's batch
        batch = msg.encode(msg.CommandBatch(seq=i + 1, ids=["v01"], rows=[row]))
        for s in (observer, other_vehicle, rogue):
            s.put(key, _cmd(2**62 + i, 13.81))
            s.put(bkey, batch)
        time.sleep(0.005)  # the attack's own pace
    rogue.put(key, _cmd(2**62, 0.0))  # seq poisoning, command and update
    poison = msg.StateUpdate(
        seq=2**62, x=30.0, y=30.0, z=0.0, vx=0.0, vy=0.0, vz=0.0, phi=0.0, theta=0.0, psi=0.0
    )
    rogue.put(keys.update(arena.arena, "v01"), msg.encode(poison))
    observer.put(keys.fault(arena.arena, "kill", "v01"), b"")  # no fault from an observer
    ev = faults.encode(faults.make_fault("kill", "v01", source="test"))
    observer.put(faults.event_key(arena.arena, faults.decode_event(ev)), ev)
    arena.wait(lambda: arena.tel["v01"].foreign >= 400, 20.0, "the rogue ground's commands")
    arena.holds(
        lambda: arena.all_flying(ids) and abs(arena.truth["v01"][-1].z - 1.0) < 0.15,
        ids,
        2.0,
        "v01 and v02 hover at 1 m under their owner",
    )
    left = [tr for v in ids for tr in arena.tel[v].transitions if tr.t > t0[v]]
    assert not left, (left, arena.seen())
    assert arena.tel["v01"].owner == "ground" and arena.tel["v01"].stale_cmd == 0
    assert arena.alive("v01"), arena.log("v01")


@pytest.mark.live
def test_a_second_ground_station_is_refused_unless_it_takes_over(arena):
    ids = _fly(arena, 2)
    p = _run(arena, "offboard", "--mission", "hover", "--duration", "5")
    _one_line_exit_2(p, "already has a ground station", "ground", "--take-over")
    assert arena.all_flying(ids)
    arena.start("offboard2", "offboard", "--mission", "hover", "--take-over")
    arena.wait(
        lambda: all(arena.tel[v].owner.startswith("ground-") for v in ids), 20.0, "taken over"
    )
    epoch = {v: arena.tel[v].lease_epoch for v in ids}
    arena.run_on(ids, 1.0, "1 s under the second ground station")
    assert arena.all_flying(ids) and all(epoch[v] >= 2 for v in ids), arena.seen()
    arena.wait(lambda: "is owned by ground-" in arena.log("offboard"), 10.0, "the first told")
    arena.kill("offboard2")  # it goes: the first takes its vehicles back
    arena.wait(
        lambda: all(arena.tel[v].owner == "ground" for v in ids) and arena.all_flying(ids),
        TAKEOFF,
        "the first ground station flying them again",
    )


@pytest.mark.live
def test_a_live_identity_cannot_be_started_twice(arena, monkeypatch):
    ids = _fly(arena, 2, per_process=2)  # one process hosts v01 and v02
    t0 = {v: arena.clock(v) for v in ids}
    _one_line_exit_2(_run(arena, "vehicle", "--id", "v01", "--duration", "5"), "v01")
    _one_line_exit_2(_run(arena, "mocap", "--duration", "5"), "mocap")
    _one_line_exit_2(_run(arena, "offboard", "--id", "ground", "--take-over"), "ground")
    up = subprocess.run(
        [*ARENA, "up", "--vehicles", "1", "--no-dashboard", "--router-port", str(arena.port)],
        cwd=ROOT,
        env=arena.env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    _one_line_exit_2(up, str(arena.port), "taken")
    # a second `arena up` that lost the race for the port (it looked free): its own router could
    # not bind, so it reached ours; it sees our live tokens and stops before starting anything
    from arena import launcher

    monkeypatch.setattr(launcher, "port_taken", lambda host, port: False)
    said = io.StringIO()
    rc = launcher.up(1, arena.port, dashboard=False, log=said, state_dir=str(arena.state))
    assert rc == 2 and "already has live processes" in said.getvalue(), said.getvalue()
    assert "vehicle/v01" in said.getvalue() and "processes on tcp/" not in said.getvalue()
    # a clone of v02's truth from v02's own credential: mocap refuses it, v02 flies on
    clone = arena.session_as("vehicle", ["v02"])
    pub = clone.declare_publisher(keys.batch(arena.arena, "v02", "truth"))
    row = [2.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    for k in range(400):
        pub.put(msg.encode(msg.TruthBatch(seq=k, t=float(k) * 0.005, ids=["v02"], rows=[row])))
        time.sleep(0.005)  # the clone's own 200 Hz
    arena.wait(lambda: "refusing the truth of v02" in arena.log("mocap"), 10.0, "refused")
    arena.run_on(ids, 1.0, "1 s more")
    assert arena.all_flying(ids) and abs(arena.truth["v02"][-1].x - 2.0) > 1.0, arena.seen()
    assert not any(arena.entered(v, "emergency_hover", t0[v]) for v in ids), arena.seen()


@pytest.mark.live
def test_arena_up_restarts_a_dead_router_mocap_and_ground_station(tmp_path, arena):
    """SIGKILL the router, the mocap service and the ground station of an `arena up` in turn:
    each is started again, and the fleet flies again with no operator action."""
    arena.port = free_port()
    arena.endpoint = f"tcp/127.0.0.1:{arena.port}"
    log = open(tmp_path / "up.log", "wb")
    up = subprocess.Popen(
        [*ARENA, "up", "--vehicles", "2", "--no-dashboard", "--router-port", str(arena.port),
         "--mission", "hover"],
        cwd=ROOT, env=arena.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    log.close()

    def text() -> str:
        return (tmp_path / "up.log").read_text(errors="replace")

    ids = ["v01", "v02"]
    try:
        wait_for(lambda: "all 2 vehicles in offboard flight" in text(), 120.0, "up", details=text)
        arena.observe()
        arena.wait(lambda: arena.all_flying(ids), 30.0, "the test sees the fleet fly")
        for role in ("router", "mocap", "offboard"):
            os.kill(_child_pid(role, arena.port), signal.SIGKILL)
            wait_for(
                lambda r=role: f"{r} started again" in text(), 30.0, f"{role} back", details=text
            )
            t = {v: arena.clock(v) for v in ids}
            arena.wait(
                lambda t=t: all(arena.tel[v].t > t[v] + 0.5 for v in ids) and arena.all_flying(ids),
                TAKEOFF,
                f"the fleet flying again after the {role} came back",
            )
            text_now = text()
            assert (
                text_now.count("started again") == ("router", "mocap", "offboard").index(role) + 1
            ), text_now
        assert up.poll() is None, text()
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            try:
                up.wait(30)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(up.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def _child_pid(role: str, port: int) -> int:
    """The pid of `arena up`'s child ``role`` on the router port ``port``."""
    out = subprocess.run(["ps", "-ww", "-eo", "pid,args"], capture_output=True, text=True).stdout
    for line in out.splitlines():
        if f"-m arena {role} " in line and f"127.0.0.1:{port}" in line:
            return int(line.split()[0])
    raise AssertionError(f"no {role} process on port {port}\n{out}")


def test_phases_are_the_telemetry_vocabulary():
    """The lease fields travel in telemetry beside the phase (schema 2 peers only)."""
    t = msg.Telemetry(
        seq=1, id="v01", t=0.0, phase=PHASES[0], reason="none", x=0.0, y=0.0, z=0.0, vx=0.0,
        vy=0.0, vz=0.0, phi=0.0, theta=0.0, psi=0.0, cmd_age=0.0, update_age=0.0,
        mocap_ok=True, rejected_cmd=0, rejected_update=0, rejected_decode=0, stale_cmd=0,
        steps=0, late_steps=0, owner="ground", lease_epoch=3, foreign=7,
    )  # fmt: skip
    back = msg.decode(msg.encode(t), msg.Telemetry)
    assert (back.owner, back.lease_epoch, back.foreign) == ("ground", 3, 7)
    old = msgspec.structs.replace(t, schema=1)
    with pytest.raises(msg.RejectedMessage):
        msg.decode(msg.encode(old), msg.Telemetry)
