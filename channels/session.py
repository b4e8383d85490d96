"""The one Zenoh module of the arena: sessions, the router, publishers, subscribers, liveliness.

Every arena process reaches Zenoh through these names. The choices they encode (the figures behind
them are in docs/live.md):

- Processes are **clients** of one router (``mode: "client"``): everything goes through it, so a
  dead router is a dead link, which is the fail-safe's business. A client waits a bounded time
  for its router at start-up and reconnects by itself after a restart (:data:`RECONNECT_RETRY`).
- The router is the Python API in router mode: no ``zenohd`` binary is needed, and a stock
  ``zenohd`` can take its place on the same endpoint.
- Multicast scouting is off and every endpoint is explicit; a peer or router with no ``listen``
  binds to loopback only (safe by default).
- High-rate streams are dropped under congestion, never queued, and not ``express``: an express
  put writes inline and costs the caller several times more for no latency gain on loopback.
- Never carry a session across ``fork``: use the ``spawn`` start method or separate programs.
- ``Publisher.matching_status`` is an object; ``.matching`` is the boolean. ``ZBytes`` is not a
  buffer: call ``payload.to_bytes()``. Keep a reference to every token, publisher and
  channel-handler subscriber for as long as it must live: dropping it undeclares it.
"""

from __future__ import annotations

import json
import os
import signal
import threading
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from channels.args import DEFAULT_ENDPOINT as LOOPBACK_ROUTER
from channels.credentials import Credential, Store

MODES = ("client", "peer", "router")

LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
CONNECT_TIMEOUT_MS = 10_000
"""How long a client waits for its router at start-up before ``zenoh.ZError``."""

RECONNECT_RETRY: dict[str, Any] = {
    "period_init_ms": 100,
    "period_max_ms": 1000,
    "period_increase_factor": 2,
}
"""Client reconnect after a router restart: first retry after 100 ms, backing off to 1 s."""

MSGPACK = zenoh.Encoding("application/msgpack")
"""Encoding declared on our publishers so generic tools can tell what the bytes are."""


def _set(config: zenoh.Config, key: str, value: Any) -> None:
    config.insert_json5(key, json.dumps(value))


def _endpoints(value: Iterable[str] | str) -> list[str]:
    eps = [value] if isinstance(value, str) else list(value)
    for ep in eps:
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"invalid endpoint {ep!r}: expected e.g. 'tcp/127.0.0.1:7447'")
    return eps


def make_config(
    mode: str = "client",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    scouting: bool = False,
    config_file: str | None = None,
    timeout_ms: int | None = None,
    credential: Credential | None = None,
) -> zenoh.Config:
    """The :class:`zenoh.Config` that :func:`open_session` opens.

    The base is ``config_file`` if given, else the file named by ``ZENOH_CONFIG`` if set, else
    zenoh's defaults. Then ``mode`` is set, ``connect``/``listen`` replace the file's when not
    None, and multicast scouting is off unless ``scouting=True``. Without a config file, a peer or
    router with no ``listen`` binds to loopback only, and every mode gets a fast reconnect. A
    client waits ``timeout_ms`` (default :data:`CONNECT_TIMEOUT_MS`) for its router. A
    ``credential`` (channels.credentials) authenticates the session to the router.
    """
    if mode not in MODES:
        raise ValueError(f"invalid mode {mode!r}: expected one of {MODES}")
    from_file = config_file is not None or bool(
        os.environ.get(zenoh.Config.DEFAULT_CONFIG_PATH_ENV)
    )
    if config_file is not None:
        config = zenoh.Config.from_file(config_file)
    elif from_file:
        config = zenoh.Config.from_env()  # reads the file named by ZENOH_CONFIG
    else:
        config = zenoh.Config()
    _set(config, "mode", mode)
    if connect is not None:
        _set(config, "connect/endpoints", _endpoints(connect))
    if listen is not None:
        _set(config, "listen/endpoints", _endpoints(listen))
    elif not from_file:
        if mode == "router":
            _set(config, "listen/endpoints", [LOOPBACK_ROUTER])
        elif mode == "peer":
            _set(config, "listen/endpoints", [LOOPBACK_ANY_PORT])
    _set(config, "scouting/multicast/enabled", bool(scouting))
    if not scouting:
        # nothing to scout for, so open() does not wait 500 ms for replies
        _set(config, "scouting/delay", 0)
    # gossip stays on: peers behind a router need it to find each other
    if not from_file:
        _set(config, "connect/retry", RECONNECT_RETRY)
    if mode == "client":
        _set(config, "connect/timeout_ms", CONNECT_TIMEOUT_MS if timeout_ms is None else timeout_ms)
    if credential is not None:
        _set(config, "transport/auth/usrpwd/user", credential.user)
        _set(config, "transport/auth/usrpwd/password", credential.password)
    return config


def open_session(
    mode: str = "client",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    *,
    timeout_ms: int | None = None,
    scouting: bool = False,
    config_file: str | None = None,
    credential: Credential | None = None,
) -> zenoh.Session:
    """Open a Zenoh session (a client by default; see :func:`make_config`).

    A client raises ``zenoh.ZError`` if no router answers on ``connect`` within ``timeout_ms``,
    or if the router refuses its credential.
    """
    cfg = make_config(mode, connect, listen, scouting, config_file, timeout_ms, credential)
    return zenoh.open(cfg)


def router_config(
    listen: list[str] | str,
    connect: list[str] | str | None = None,
    store: Store | None = None,
) -> zenoh.Config:
    """Config of an in-process router listening on ``listen`` and, if ``connect`` is given,
    linking to the routers there (a multi-host mesh: each host's processes use their own router,
    and the routers carry the traffic between hosts).

    With a credential ``store`` the router admits only its users (user/password authentication)
    and enforces their roles' access control (channels.access); a linked router authenticates as
    the store's ``router`` user."""
    listen, connect = _endpoints(listen), _endpoints(connect) if connect else []
    cfg = make_config("router", connect=connect or None, listen=listen)
    if store is not None:
        for key, value in secured_router(store, linking=bool(connect)).items():
            _set(cfg, key, value)
    return cfg


def secured_router(store: Store, linking: bool = False) -> dict[str, Any]:
    """The configuration keys that make a router admit only the users of ``store`` and enforce
    their access control (for our router, or a stock ``zenohd``: :func:`zenohd_config`).

    A link between routers is authenticated one way: the router that links (a second host's,
    ``linking``) is the user ``router`` of the one it links to, the hub; the hub is known to it
    by the hub's id, which only holders of the router password can compute."""
    from channels.access import router_acl

    peer = store.users["router"]
    out: dict[str, Any] = {
        "transport/auth/usrpwd/dictionary_file": str(store.dictionary),
        "transport/auth/usrpwd/user": peer.user,
        "transport/auth/usrpwd/password": peer.password,
    }
    if linking:
        out["access_control"] = router_acl(store, [hub_id(peer.password)])
    else:
        out["id"] = hub_id(peer.password)
        out["access_control"] = router_acl(store)
    return out


def zenohd_config(store: Store, listen: list[str]) -> str:
    """A JSON5 configuration for the stock ``zenohd`` as the arena's hub router: the same users
    and access control as `arena router` (``zenohd -c FILE``)."""
    doc: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": _endpoints(listen)},
        "scouting": {"multicast": {"enabled": False}},
    }
    for key, value in secured_router(store).items():
        node = doc
        *path, leaf = key.split("/")
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = value
    return json.dumps(doc, indent=1) + "\n"


def hub_id(secret: str) -> str:
    """The Zenoh id of an arena's hub router (one that other routers link to): 16 hex digits
    derived from the router user's password (no leading zero, as Zenoh asks)."""
    import hashlib
    import hmac

    digest = hmac.new(secret.encode(), b"zenoh-arena hub router", hashlib.sha256).hexdigest()
    return "1" + digest[:15]


def run_router(
    listen: list[str] | str,
    stop: threading.Event | None = None,
    *,
    connect: list[str] | str | None = None,
    ready: Callable[[], object] | None = None,
    config_file: str | None = None,
    store: Store | None = None,
) -> None:
    """Run a Zenoh router until stopped.

    Blocks until ``stop`` is set or, when called from the main thread, SIGTERM/SIGINT arrives.
    ``ready`` (e.g. ``event.set``) is called once the router listens. ``connect`` links it to other
    routers; it opens whether or not they answer yet and keeps retrying, so the routers of a mesh
    can start in any order. Closing it on return drops every client's link (their liveliness
    tokens disappear at once).
    """
    stop = stop if stop is not None else threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        if config_file is None:
            session = zenoh.open(router_config(listen, connect, store))
        else:
            session = open_session(
                "router",
                connect=None if not connect else _endpoints(connect),
                listen=_endpoints(listen),
                config_file=config_file,
            )
        try:
            if ready is not None:
                ready()
            while not stop.wait(0.2):  # short waits so a signal handler gets to run
                pass
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def start_router_thread(
    listen: list[str] | str, timeout: float = 10.0, store: Store | None = None
) -> tuple[threading.Thread, threading.Event]:
    """Start :func:`run_router` in a daemon thread; return (thread, stop) once it listens."""
    stop, ready = threading.Event(), threading.Event()
    errors: list[BaseException] = []

    def target() -> None:
        try:
            run_router(listen, stop, ready=ready.set, store=store)
        except BaseException as exc:  # reported to the caller below
            errors.append(exc)
            ready.set()

    thread = threading.Thread(target=target, name="zenoh-router", daemon=True)
    thread.start()
    if not ready.wait(timeout):
        stop.set()
        raise TimeoutError(f"router on {listen} did not start within {timeout} s")
    if errors:
        raise errors[0]
    return thread, stop


# --- publishers --------------------------------------------------------------------------------


def command_publisher(session: zenoh.Session, key: str, express: bool = False) -> zenoh.Publisher:
    """The command channel: real-time priority, dropped (never queued) under congestion.

    A late command is worse than a missing one: the next is 17 ms away and sequence numbers show
    the gap. ``express`` is for benchmarks only (see the module docstring).
    """
    return session.declare_publisher(
        key,
        encoding=MSGPACK,
        express=express,
        priority=zenoh.Priority.REAL_TIME,
        congestion_control=zenoh.CongestionControl.DROP,
    )


def data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """The data channel (state updates, events): reliable, the sender waits for queue space
    rather than drop; behind commands in priority."""
    return session.declare_publisher(
        key,
        encoding=MSGPACK,
        priority=zenoh.Priority.DATA,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


def stream_publisher(session: zenoh.Session, key: str, express: bool = False) -> zenoh.Publisher:
    """Latest-value streams (truth, poses, telemetry): dropped under congestion, never blocking
    an 800 Hz loop."""
    return session.declare_publisher(
        key,
        encoding=MSGPACK,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.DATA_HIGH,
        express=express,
    )


def matching(publisher: zenoh.Publisher) -> bool:
    """True when some subscriber matches this publisher (a ~1-2 us query: poll it at a few Hz,
    not per message); True as well if the publisher cannot tell."""
    try:
        return bool(publisher.matching_status.matching)
    except Exception:
        return True


def wait_matching(entity: zenoh.Publisher | zenoh.Querier, timeout: float = 5.0) -> bool:
    """Wait until a publisher (or querier) has a matching subscriber (queryable); True if it does.

    Used at start-up and in tests so the first message is not put before the routes exist.
    """
    done = threading.Event()
    if entity.matching_status.matching:
        return True
    listener = entity.declare_matching_listener(lambda status: status.matching and done.set())
    try:
        return entity.matching_status.matching or done.wait(timeout)
    finally:
        listener.undeclare()


# --- subscribers ---------------------------------------------------------------------------------


def latest_subscriber(
    session: zenoh.Session, key: str, capacity: int = 1
) -> zenoh.Subscriber[zenoh.Handler[zenoh.Sample]]:
    """A subscriber keeping only the newest ``capacity`` samples (a RingChannel): a slow reader
    never blocks Zenoh's network thread. Drain with :func:`drain_latest` or ``try_recv()``."""
    return session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))


def queue_subscriber(
    session: zenoh.Session, key: str, capacity: int = 1024
) -> zenoh.Subscriber[zenoh.Handler[zenoh.Sample]]:
    """A subscriber delivering every sample in order (a FifoChannel of ``capacity``).

    When the queue is full, Zenoh's network thread *blocks* until the reader catches up, stalling
    every other delivery on that session: size ``capacity`` for the worst burst and keep reading.
    """
    return session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))


def callback_subscriber(
    session: zenoh.Session, key: str, callback: Callable[[zenoh.Sample], None]
) -> zenoh.Subscriber:
    """A subscriber whose ``callback`` runs on Zenoh's network thread as each sample arrives.

    For where the arrival itself matters (the vehicle latches a command as a radio interrupt
    would; the mocap service notes when a truth arrived). The callback holds the GIL, so it never
    runs in the middle of a compiled step; it must not call the Zenoh API except ``put``.
    """
    return session.declare_subscriber(key, zenoh.handlers.Callback(callback, indirect=False))


def drain_latest(sub: zenoh.Subscriber[zenoh.Handler[zenoh.Sample]]) -> zenoh.Sample | None:
    """Return the newest sample waiting on ``sub`` (discarding older ones) or None; never blocks."""
    last = None
    while (sample := sub.try_recv()) is not None:
        last = sample
    return last


# --- liveliness -----------------------------------------------------------------------------------


def declare_alive(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token: it lives as long as the session (and its link) does.

    A process killed with SIGKILL closes its socket, so its tokens vanish within milliseconds; a
    frozen one is noticed only when its link lease expires (10 s by default).
    """
    return session.liveliness().declare_token(key)


def liveliness_subscriber(
    session: zenoh.Session, key: str, history: bool = True, capacity: int = 1024
) -> zenoh.Subscriber[zenoh.Handler[zenoh.Sample]]:
    """Tokens appearing (``SampleKind.PUT``) and disappearing (``SampleKind.DELETE``).

    ``history=True`` also reports tokens alive before the subscription. A FIFO so no transition is
    lost. Treat PUT as idempotent: around declaration time the same token can be reported twice.
    """
    return session.liveliness().declare_subscriber(
        key, zenoh.handlers.FifoChannel(capacity), history=history
    )


def alive_keys(session: zenoh.Session, key: str, timeout: float = 2.0) -> set[str]:
    """Keys of the liveliness tokens currently alive matching ``key`` (a one-off query)."""
    replies = session.liveliness().get(key, timeout=timeout)
    return {str(r.ok.key_expr) for r in replies if r.ok is not None}


def is_put(sample: zenoh.Sample) -> bool:
    """A liveliness sample that announces a token (False: one that went away)."""
    return sample.kind == zenoh.SampleKind.PUT


def track_alive(sub, arena: str, ids: set[str]) -> None:
    """Drain a :func:`liveliness_subscriber` of ``alive/<role>/<id>`` keys into ``ids``, the ids
    whose token is alive (a key of another shape is ignored)."""
    from channels import keys

    while (s := sub.try_recv()) is not None:
        try:
            _, ident = keys.parse_alive(s.key_expr, arena)
        except ValueError:
            continue
        if is_put(s):
            ids.add(ident)
        else:
            ids.discard(ident)


# --- queries --------------------------------------------------------------------------------------


class QueryFailed(RuntimeError):
    """A query got an error reply (including zenoh's "Timeout" when a queryable is too slow)."""


def query(
    session: zenoh.Session, selector: str, *, payload: bytes | None = None, timeout: float = 2.0
) -> list[zenoh.Sample]:
    """Run a ``get`` and return the reply samples; raise :class:`QueryFailed` on any error reply.

    With no matching queryable at all the result is simply empty.
    """
    samples: list[zenoh.Sample] = []
    errors: list[str] = []
    for reply in session.get(selector, payload=payload, timeout=timeout):
        if reply.ok is not None:
            samples.append(reply.ok)
        else:
            errors.append(reply.err.payload.to_string())
    if errors:
        raise QueryFailed(f"{selector}: {errors}")
    return samples
