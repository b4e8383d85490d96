"""Real Zenoh sessions on loopback: session factory, QoS publishers, handlers, liveliness, queries,
router restart, and the key schema.

Every test gets its own router (``run_router`` in a thread) on a free port, multicast scouting off,
and every session it opens is closed at teardown. Waits are bounded by generous deadlines so a
broken build fails instead of hanging; nothing asserts on latency. These take a moment each and are
fast; the one that starts two `arena router` processes is marked ``live``.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator

import msgspec
import pytest
import zenoh

from channels import keys, messages
from channels import session as zs

DEADLINE = 20.0  # s; only ever reached when something is broken


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Router:
    """A run_router thread on its own loopback port."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.thread: threading.Thread | None = None
        self.stop_event: threading.Event | None = None
        self.start()

    def start(self) -> None:
        self.thread, self.stop_event = zs.start_router_thread([self.endpoint])

    def stop(self) -> None:
        assert self.thread is not None and self.stop_event is not None
        self.stop_event.set()
        self.thread.join(DEADLINE)
        assert not self.thread.is_alive(), "run_router did not return after stop was set"


@pytest.fixture
def router() -> Iterator[Router]:
    r = Router()
    yield r
    if r.thread is not None and r.thread.is_alive():
        r.stop()


@pytest.fixture
def open_session(router: Router) -> Iterator[Callable[..., zenoh.Session]]:
    """Factory: ``open_session(mode)`` connected to this test's router; all closed at teardown."""
    opened: list[zenoh.Session] = []

    def factory(mode: str = "client", **kw) -> zenoh.Session:
        s = zs.open_session(mode, connect=[router.endpoint], **kw)
        opened.append(s)
        return s

    yield factory
    for s in opened:
        s.close()


def recv(sub, deadline: float = DEADLINE) -> zenoh.Sample:
    """Like ``sub.recv()`` but fails instead of hanging forever when nothing comes."""
    end = time.monotonic() + deadline
    while (s := sub.try_recv()) is None:
        if time.monotonic() > end:
            raise AssertionError(f"no sample on {sub.key_expr} within {deadline} s")
        time.sleep(0.0005)  # the polling interval
    return s


def recv_until(sub, pred: Callable[[zenoh.Sample], bool], deadline: float = DEADLINE):
    """Samples received (in order) up to and including the first matching ``pred``."""
    seen = []
    end = time.monotonic() + deadline
    while time.monotonic() < end:
        s = sub.try_recv()
        if s is None:
            time.sleep(0.001)  # the polling interval
            continue
        seen.append(s)
        if pred(s):
            return seen
    raise AssertionError(f"expected sample never arrived; got {[str(x.key_expr) for x in seen]}")


def command(seq: int) -> messages.Command:
    return messages.Command(seq=seq, c=9.81, p=0.1, q=-0.2, r=0.05, mocap_ok=True, sent_ns=seq)


# --- pub/sub -------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_command_round_trip(open_session, mode: str) -> None:
    vehicle_side = open_session(mode)
    offboard = open_session(mode)
    sub = zs.latest_subscriber(vehicle_side, keys.vehicle("fma", "*", "cmd"))
    pub = zs.command_publisher(offboard, keys.cmd("fma", "v-07"))
    assert zs.wait_matching(pub, DEADLINE), "subscriber never matched the publisher"

    sent = command(42)
    pub.put(messages.encode(sent))
    sample = recv(sub)

    assert keys.parse(sample.key_expr) == ("v-07", "cmd")
    got = messages.decode(sample.payload.to_bytes(), messages.Command)
    assert got == sent
    # the QoS set by command_publisher travels with the sample
    assert sample.priority == zenoh.Priority.REAL_TIME
    assert sample.congestion_control == zenoh.CongestionControl.DROP
    assert sample.express is False  # queued, not written inline by the caller
    assert str(sample.encoding) == "application/msgpack"


def test_command_publisher_and_data_publisher_qos(open_session) -> None:
    s = open_session()
    cmd_pub = zs.command_publisher(s, keys.cmd(None, "v1"))
    data_pub = zs.data_publisher(s, keys.update(None, "v1"))
    assert cmd_pub.priority == zenoh.Priority.REAL_TIME
    assert cmd_pub.congestion_control == zenoh.CongestionControl.DROP
    assert data_pub.priority == zenoh.Priority.DATA
    assert data_pub.congestion_control == zenoh.CongestionControl.BLOCK
    assert data_pub.reliability == zenoh.Reliability.RELIABLE


def test_data_channel_fifo_delivers_everything_in_order(open_session) -> None:
    rx, tx = open_session(), open_session()
    sub = zs.queue_subscriber(rx, keys.update("fma", "v1"), capacity=512)
    pub = zs.data_publisher(tx, keys.update("fma", "v1"))
    assert zs.wait_matching(pub, DEADLINE)
    n = 300
    for seq in range(n):
        upd = messages.StateUpdate(
            seq=seq, x=0.0, y=0.0, z=1.0, vx=0, vy=0, vz=0, phi=0, theta=0, psi=0
        )
        pub.put(messages.encode(upd))
    seqs = [
        messages.decode(recv(sub).payload.to_bytes(), messages.StateUpdate).seq for _ in range(n)
    ]
    assert seqs == list(range(n))


def test_ring_channel_keeps_only_the_newest(open_session) -> None:
    rx, tx = open_session(), open_session()
    key = keys.mocap("fma", "v1")
    ring = zs.latest_subscriber(rx, key, capacity=1)
    fifo = zs.queue_subscriber(rx, key)  # same session: tells us when everything has arrived
    pub = zs.data_publisher(tx, key)
    assert zs.wait_matching(pub, DEADLINE)
    n = 200
    for seq in range(n):
        pub.put(msgspec.msgpack.encode(seq))

    recv_until(fifo, lambda s: msgspec.msgpack.decode(s.payload.to_bytes()) == n - 1)
    # Samples are pushed to both handlers in one pass, so the ring now holds n-2 or n-1.
    got = [msgspec.msgpack.decode(recv(ring).payload.to_bytes())]
    while got[-1] != n - 1:
        got.append(msgspec.msgpack.decode(recv(ring).payload.to_bytes()))
    assert len(got) <= 2, f"ring channel of capacity 1 kept old samples: {got}"
    assert zs.drain_latest(ring) is None


def test_zenoh_api_inside_a_default_callback_works(open_session) -> None:
    """A plain Python callback runs on its own thread, so it may publish (an echo here)."""
    a, b = open_session(), open_session()
    echo_pub = a.declare_publisher("test/echo")
    a_sub = a.declare_subscriber("test/trigger", lambda s: echo_pub.put(s.payload.to_bytes()))
    echoes = zs.queue_subscriber(b, "test/echo")
    trigger = b.declare_publisher("test/trigger")
    assert zs.wait_matching(trigger, DEADLINE) and zs.wait_matching(echo_pub, DEADLINE)
    trigger.put(b"ping")
    assert recv(echoes).payload.to_bytes() == b"ping"
    a_sub.undeclare()


# --- liveliness ----------------------------------------------------------------------------------


def wait_alive(session: zenoh.Session, key: str, present: bool) -> None:
    end = time.monotonic() + DEADLINE
    while time.monotonic() < end:
        if (key in zs.alive_keys(session, keys.alive("fma", "*", "*"))) == present:
            return
        time.sleep(0.01)  # the polling interval
    raise AssertionError(f"{key} {'never appeared' if present else 'never went away'}")


def test_liveliness_token_appears_and_disappears(open_session) -> None:
    observer = open_session()
    watch = zs.liveliness_subscriber(observer, keys.alive("fma", "*", "*"))
    vehicle_session = open_session("peer")
    key = keys.alive("fma", "vehicle", "v1")

    token = zs.declare_alive(vehicle_session, key)
    seen = recv_until(watch, lambda s: str(s.key_expr) == key)
    assert seen[-1].kind == zenoh.SampleKind.PUT
    assert keys.parse_alive(seen[-1].key_expr) == ("vehicle", "v1")
    wait_alive(observer, key, present=True)

    token.undeclare()
    recv_until(watch, lambda s: str(s.key_expr) == key and s.kind == zenoh.SampleKind.DELETE)
    wait_alive(observer, key, present=False)

    # closing the session withdraws its tokens too
    key2 = keys.alive("fma", "mocap", "m0")
    token2 = zs.declare_alive(vehicle_session, key2)
    recv_until(watch, lambda s: str(s.key_expr) == key2 and s.kind == zenoh.SampleKind.PUT)
    vehicle_session.close()
    recv_until(watch, lambda s: str(s.key_expr) == key2 and s.kind == zenoh.SampleKind.DELETE)
    del token2


def test_dropping_the_token_object_withdraws_it(open_session) -> None:
    """Gotcha: a token nobody references is undeclared at once (keep it for the process life)."""
    observer, holder = open_session(), open_session()
    watch = zs.liveliness_subscriber(observer, keys.alive("fma", "*", "*"))
    # First make sure the subscription is in place: a token born and gone before it is never seen.
    kept_key = keys.alive("fma", "vehicle", "kept")
    kept = zs.declare_alive(holder, kept_key)
    recv_until(watch, lambda s: str(s.key_expr) == kept_key)
    key = keys.alive("fma", "vehicle", "forgotten")
    zs.declare_alive(holder, key)  # result dropped on purpose
    recv_until(watch, lambda s: str(s.key_expr) == key and s.kind == zenoh.SampleKind.DELETE)
    assert key not in zs.alive_keys(observer, keys.alive("fma", "*", "*"))
    kept.undeclare()


def test_liveliness_history_reports_tokens_declared_earlier(open_session) -> None:
    key = keys.alive("fma", "offboard", "gs")
    holder = open_session()
    token = zs.declare_alive(holder, key)
    observer = open_session()
    wait_alive(observer, key, present=True)
    watch = zs.liveliness_subscriber(observer, keys.alive("fma", "*", "*"), history=True)
    seen = recv_until(watch, lambda s: str(s.key_expr) == key)
    assert seen[-1].kind == zenoh.SampleKind.PUT
    token.undeclare()


CHILD = textwrap.dedent(
    """
    import sys, time
    from channels import session as zs
    s = zs.open_session("client", connect=[sys.argv[1]])
    token = zs.declare_alive(s, sys.argv[2])
    print("ready", flush=True)
    time.sleep(600)  # hold the token until the test kills this process
    """
)


def test_liveliness_token_of_a_sigkilled_process_disappears(open_session, router) -> None:
    observer = open_session()
    watch = zs.liveliness_subscriber(observer, keys.alive("fma", "*", "*"))
    key = keys.alive("fma", "vehicle", "doomed")
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, router.endpoint, key], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout.readline().strip() == "ready"
        recv_until(watch, lambda s: str(s.key_expr) == key and s.kind == zenoh.SampleKind.PUT)
        child.send_signal(signal.SIGKILL)
        recv_until(watch, lambda s: str(s.key_expr) == key and s.kind == zenoh.SampleKind.DELETE)
    finally:
        child.kill()
        child.wait(DEADLINE)
    assert child.returncode == -signal.SIGKILL


# --- queries -------------------------------------------------------------------------------------


def test_queryable_answers(open_session) -> None:
    server, client = open_session("peer"), open_session()
    current = [{"kind": "mocap_outage", "target": "all"}]

    def on_query(query: zenoh.Query) -> None:
        who = query.parameters.get("who", "nobody")
        query.reply(query.key_expr, msgspec.msgpack.encode({"faults": current, "who": who}))

    q = server.declare_queryable(keys.faults("fma"), on_query)
    querier = client.declare_querier(keys.faults("fma"))
    assert zs.wait_matching(querier, DEADLINE), "queryable never matched"

    replies = zs.query(client, keys.faults("fma") + "?who=test")
    assert len(replies) == 1
    assert str(replies[0].key_expr) == "arena/fma/faults"
    assert msgspec.msgpack.decode(replies[0].payload.to_bytes()) == {
        "faults": current,
        "who": "test",
    }
    q.undeclare()


def test_query_error_reply_raises(open_session) -> None:
    server, client = open_session(), open_session()
    q = server.declare_queryable("test/broken", lambda query: query.reply_err(b"no such fault"))
    assert zs.wait_matching(client.declare_querier("test/broken"), DEADLINE)
    with pytest.raises(zs.QueryFailed, match="no such fault"):
        zs.query(client, "test/broken")
    q.undeclare()


def test_query_without_queryable_is_empty(open_session) -> None:
    assert zs.query(open_session(), "test/nobody/home", timeout=1.0) == []


# --- router lifecycle ----------------------------------------------------------------------------


def _arena_router(log, port: int, *connect: int) -> subprocess.Popen:
    """`arena router` listening on ``port``, linking to the routers on ``connect`` ports."""
    from arena.launcher import ARENA

    # the linking of routers, not their access control (tests/test_access.py, test_multihost.py)
    argv = [*ARENA, "router", "--listen", f"tcp/127.0.0.1:{port}", "--insecure"]
    for c in connect:
        argv += ["--connect", f"tcp/127.0.0.1:{c}"]
    with open(log, "wb") as f:
        return subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(DEADLINE)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(DEADLINE)


def _delivered(pub_session: zenoh.Session, sub_session: zenoh.Session, key: str) -> bytes:
    """Put on ``key`` from one session until the other receives it (routes take a moment)."""
    sub = zs.queue_subscriber(sub_session, key)
    pub = zs.data_publisher(pub_session, key)
    end = time.monotonic() + DEADLINE
    n = 0
    while time.monotonic() < end:
        n += 1
        pub.put(messages.encode(command(n)))
        got = sub.try_recv()
        if got is None:
            time.sleep(0.05)  # a put every 50 ms until the routes are in place
            got = sub.try_recv()
        if got is not None:
            return got.payload.to_bytes()
    raise AssertionError(f"{key}: nothing crossed between the two routers in {DEADLINE} s")


@pytest.mark.live
def test_arena_router_connect_links_two_routers(tmp_path) -> None:
    """`arena router --connect EP`: a client of one router and a client of the other hear each
    other, both ways. The linking router starts first, before the one it links to exists: it
    keeps retrying, so the routers of a mesh can start in any order."""
    from arena.launcher import wait_port

    port_a, port_b = free_port(), free_port()
    b = _arena_router(tmp_path / "b.log", port_b, port_a)  # links to A, which is not up yet
    a = None
    sessions: list[zenoh.Session] = []
    try:
        assert wait_port("127.0.0.1", port_b, DEADLINE), (tmp_path / "b.log").read_text()
        a = _arena_router(tmp_path / "a.log", port_a)
        assert wait_port("127.0.0.1", port_a, DEADLINE), (tmp_path / "a.log").read_text()
        on_a = zs.open_session("client", connect=[f"tcp/127.0.0.1:{port_a}"])
        sessions.append(on_a)
        on_b = zs.open_session("client", connect=[f"tcp/127.0.0.1:{port_b}"])
        sessions.append(on_b)
        # each client sees only its own router
        assert len(on_a.info.routers_zid()) == 1 and len(on_b.info.routers_zid()) == 1
        assert on_a.info.routers_zid() != on_b.info.routers_zid()
        got = _delivered(on_a, on_b, "test/a2b")
        assert messages.decode(got, messages.Command).c == 9.81
        got = _delivered(on_b, on_a, "test/b2a")
        assert messages.decode(got, messages.Command).c == 9.81
    finally:
        for s in sessions:
            s.close()
        for proc in (b, a):
            if proc is not None:
                _stop(proc)
    logs = {n: (tmp_path / f"{n}.log").read_text()[-2000:] for n in ("a", "b")}
    assert b.returncode == 0 and a.returncode == 0, (b.returncode, a.returncode, logs)


def test_router_config_connect() -> None:
    get = lambda c, k: json.loads(c.get_json(k))  # noqa: E731
    cfg = zs.router_config("tcp/127.0.0.1:7999", connect="tcp/127.0.0.1:7998")
    assert get(cfg, "mode") == "router"
    assert get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7998"]
    assert get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7999"]
    assert get(zs.router_config("tcp/127.0.0.1:7999"), "connect/endpoints") == []


def test_run_router_stops_and_then_clients_cannot_connect(router) -> None:
    s = zs.open_session("client", connect=[router.endpoint])
    assert len(s.info.routers_zid()) == 1
    s.close()
    router.stop()
    with pytest.raises(zenoh.ZError):
        zs.open_session("client", connect=[router.endpoint], timeout_ms=300)


def test_client_reconnects_after_router_restart(router) -> None:
    rx = zs.open_session("client", connect=[router.endpoint])
    tx = zs.open_session("client", connect=[router.endpoint])
    try:
        sub = zs.queue_subscriber(rx, "test/restart")
        pub = zs.data_publisher(tx, "test/restart")
        assert zs.wait_matching(pub, DEADLINE)
        pub.put(b"before")
        assert recv(sub).payload.to_bytes() == b"before"

        router.stop()
        router.start()  # same port

        # Both clients must reconnect and re-declare their subscriber/publisher on their own.
        end = time.monotonic() + DEADLINE
        got = None
        while got is None and time.monotonic() < end:
            pub.put(b"after")
            time.sleep(0.02)  # a put every 20 ms until both clients are back
            got = sub.try_recv()
        assert got is not None, "clients never reconnected to the restarted router"
        assert got.payload.to_bytes() == b"after"
    finally:
        rx.close()
        tx.close()


# --- configuration -------------------------------------------------------------------------------


def get(cfg: zenoh.Config, key: str):
    return json.loads(cfg.get_json(key))  # get_json returns JSON text


def test_make_config_defaults_are_safe(monkeypatch) -> None:
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    cfg = zs.make_config("peer")
    assert get(cfg, "mode") == "peer"
    assert get(cfg, "scouting/multicast/enabled") is False
    assert get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert get(zs.router_config("tcp/127.0.0.1:7999"), "listen/endpoints") == ["tcp/127.0.0.1:7999"]
    assert get(zs.make_config("client", scouting=True), "scouting/multicast/enabled") is True
    with pytest.raises(ValueError):
        zs.make_config("master")
    with pytest.raises(ValueError):
        zs.make_config("client", connect=["127.0.0.1:7447"])


def test_config_from_env_and_file(tmp_path, monkeypatch) -> None:
    env_file = tmp_path / "env.json5"
    env_file.write_text(
        '{ queries_default_timeout: 1234, listen: { endpoints: ["tcp/127.0.0.1:0"] } }'
    )
    arg_file = tmp_path / "arg.json5"
    arg_file.write_text("{ queries_default_timeout: 4321 }")
    monkeypatch.setenv("ZENOH_CONFIG", str(env_file))
    cfg = zs.make_config("client", connect=["tcp/127.0.0.1:7447"])
    assert get(cfg, "queries_default_timeout") == 1234
    assert get(cfg, "mode") == "client"  # the argument overrides the file
    assert get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(zs.make_config(config_file=str(arg_file)), "queries_default_timeout") == 4321


# --- keys ----------------------------------------------------------------------------------------


def test_key_builders() -> None:
    assert keys.vehicle("fma", "v1", "cmd") == "arena/fma/vehicle/v1/cmd"
    assert keys.vehicle(None, "v1", "telemetry") == "arena/fma/vehicle/v1/telemetry"
    assert keys.telemetry("lab", "v_2") == "arena/lab/vehicle/v_2/telemetry"
    assert keys.mocap("fma", "v1") == "arena/fma/mocap/v1"
    assert keys.fault("fma", "mocap_outage") == "arena/fma/fault/mocap_outage/all"
    assert keys.fault("fma", "cmd_loss", "v1") == "arena/fma/fault/cmd_loss/v1"
    assert keys.faults() == "arena/fma/faults"
    assert keys.alive("fma", "vehicle", "v1") == "arena/fma/alive/vehicle/v1"
    for leaf in keys.LEAVES:
        assert keys.parse(keys.vehicle("fma", "v-9", leaf)) == ("v-9", leaf)


def test_wildcards_match_concrete_keys() -> None:
    wild = zenoh.KeyExpr(keys.vehicle("fma", "*", "telemetry"))
    assert wild.intersects(keys.telemetry("fma", "v1"))
    assert not wild.intersects(keys.cmd("fma", "v1"))
    assert not wild.intersects(keys.telemetry("other", "v1"))
    assert zenoh.KeyExpr(keys.alive("fma", "vehicle", "*")).intersects(
        keys.alive("fma", "vehicle", "x")
    )
    assert zenoh.KeyExpr(keys.mocap("fma", "*")).intersects(keys.mocap("fma", "v3"))


def test_parse() -> None:
    assert keys.parse("arena/fma/vehicle/v1/update") == ("v1", "update")
    assert keys.parse(zenoh.KeyExpr("arena/fma/mocap/v1")) == ("v1", "mocap")
    assert keys.parse("arena/lab/vehicle/v1/cmd", arena="lab") == ("v1", "cmd")
    assert keys.parse_fault("arena/fma/fault/latency/v1") == ("latency", "v1")
    assert keys.parse_alive("arena/fma/alive/dashboard/d0") == ("dashboard", "d0")


@pytest.mark.parametrize(
    "key",
    [
        "arena/fma/vehicle/v1/bogus",  # unknown leaf
        "arena/fma/vehicle/*/cmd",  # wildcard is not a concrete key
        "arena/fma/vehicle/v1",  # too short
        "arena/fma/vehicle/v1/cmd/extra",  # too long
        "other/fma/vehicle/v1/cmd",  # wrong root
        "arena/fma/faults",  # not a vehicle key
        "arena/f m a/vehicle/v1/cmd",  # bad arena
        "",
    ],
)
def test_parse_rejects(key: str) -> None:
    with pytest.raises(ValueError):
        keys.parse(key)


def test_parse_rejects_other_arena() -> None:
    with pytest.raises(ValueError, match="arena"):
        keys.parse("arena/lab/vehicle/v1/cmd", arena="fma")


@pytest.mark.parametrize("bad", ["", "a/b", "v 1", "v$1", "**", "v1*", "é", "x" * 65, "a?b", "#"])
def test_ids_are_validated(bad: str) -> None:
    with pytest.raises(ValueError):
        keys.vehicle("fma", bad, "cmd")
    with pytest.raises(ValueError):
        keys.alive("fma", "vehicle", bad)
    with pytest.raises(ValueError):
        keys.fault("fma", bad)
    with pytest.raises(ValueError):
        keys.mocap(bad, "v1")


def test_leaf_and_type_validation() -> None:
    with pytest.raises(ValueError):
        keys.vehicle("fma", "v1", "commands")
    with pytest.raises(ValueError):
        keys.vehicle("fma", 7, "cmd")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        keys.mocap("*", "v1")  # the arena is never a wildcard
