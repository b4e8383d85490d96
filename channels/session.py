"""The Zenoh session factory and the few declaration helpers every arena process uses.

Facts measured against eclipse-zenoh 1.10.2 (Python) that shape this module:

- A router is just ``zenoh.open`` with ``mode: "router"``: no ``zenohd`` binary is needed, and a
  stock ``zenohd`` can take its place on the same endpoint.
- ``scouting/delay`` (default 500 ms) makes a router's ``open`` (and, in some set-ups, a peer's)
  take half a second; with multicast off there is nothing to wait for, so :func:`open_session`
  sets it to 0 (open 1-13 ms; close 1-6 ms).
- Two *peers* connected to the same router only exchange data once gossip scouting has let them
  connect to each other directly; with gossip off they receive nothing from each other. Gossip only
  travels over sessions already established, so it stays on (it is not a network broadcast).
  Clients route everything through the router and need no scouting at all.
- A client cannot open without a reachable router (``connect/timeout_ms`` 0 by default fails at
  once; -1 waits for one). Once open, it reconnects by itself after the router restarts, retrying
  per ``connect/retry`` (default 1 s doubling to 4 s); :func:`open_session` sets a faster retry.
- A peer or router opens even when its connect endpoints are absent and keeps retrying in the
  background.
- Liveliness: a process killed with SIGKILL closes its TCP socket, so its tokens vanish in ~2 ms; a
  frozen process (SIGSTOP, dead host, partition) is noticed only when its link lease expires
  (``transport/link/tx/lease``, 10 s by default, announced by the watched process).
- ``Publisher.matching_status`` returns a ``MatchingStatus`` object that is always truthy; read
  ``.matching`` (see :func:`wait_matching`).
- ``ZBytes`` is not a buffer: call ``sample.payload.to_bytes()`` before ``msgspec`` decoding.
- Dropping the Python object of a liveliness token, publisher or channel-handler subscriber
  undeclares it at once: keep a reference for as long as it must live. (Subscribers and
  queryables with a *callback* handler run in the background until undeclared or the session
  closes.)
- ``Config.get_json(key)`` returns JSON *text*; ``json.loads`` it.
- A plain Python callable handler runs on a separate Python thread ("indirect"); calling the Zenoh
  API from it (put, get, declare, close) works. ``Callback(..., indirect=False)`` runs on the
  network thread: a ``get`` inside it stalls until its timeout, and ``session.close()`` inside it
  deadlocks. We use channel handlers (RingChannel/FifoChannel) drained by our own loops, except
  where the arrival itself matters, with ``indirect=False`` and no Zenoh call but ``put``: the
  vehicle's command subscriber (the firmware accepts a command as it arrives) and the mocap
  service's truth subscriber (it notes the arrival time). Such a callback takes the GIL, so it
  never runs in the middle of a compiled step, and waits for it while the loop runs Python.
- SCHED_FIFO helps the tail, not the median (60 Hz one-way Command through a router process,
  measured with bench/zenoh_ping.py --one-way at load 3-4): p50 0.55-0.65 ms either way, p99
  3-6 ms -> ~1 ms with the router's threads under SCHED_FIFO too. A back-to-back ping-pong timed
  the same way: p50 0.09 ms with normal scheduling, 0.25-0.27 ms with SCHED_FIFO.

Never carry a session across ``fork``: use the ``spawn`` start method or separate programs.
"""

from __future__ import annotations

import json
import os
import signal
import threading
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

MODES = ("client", "peer", "router")

DEFAULT_ROUTER_PORT = 7447
LOOPBACK_ROUTER = f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}"
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"

# Client reconnect after a router restart: first retry after 100 ms, backing off to 1 s.
RECONNECT_RETRY: dict[str, Any] = {
    "period_init_ms": 100,
    "period_max_ms": 1000,
    "period_increase_factor": 2,
}

MSGPACK = zenoh.Encoding("application/msgpack")
"""Encoding declared on our publishers so generic tools can tell what the bytes are."""


def _set(config: zenoh.Config, key: str, value: Any) -> None:
    config.insert_json5(key, json.dumps(value))


def _endpoints(value: Iterable[str]) -> list[str]:
    eps = [value] if isinstance(value, str) else list(value)
    for ep in eps:
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"invalid endpoint {ep!r}: expected e.g. 'tcp/127.0.0.1:7447'")
    return eps


def make_config(
    mode: str = "peer",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    scouting: bool = False,
    config_file: str | None = None,
) -> zenoh.Config:
    """Build the :class:`zenoh.Config` that :func:`open_session` opens (see there)."""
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
        # Safe by default (ARCHITECTURE principle 6): zenoh's defaults listen on every interface.
        if mode == "router":
            _set(config, "listen/endpoints", [LOOPBACK_ROUTER])
        elif mode == "peer":
            _set(config, "listen/endpoints", [LOOPBACK_ANY_PORT])
    _set(config, "scouting/multicast/enabled", bool(scouting))
    if not scouting:
        # Nothing to scout for on multicast, so don't spend 500 ms in open() waiting for replies.
        _set(config, "scouting/delay", 0)
    # Gossip stays enabled: peers behind a router need it to find each other (see module doc).
    if not from_file:
        _set(config, "connect/retry", RECONNECT_RETRY)
    return config


def open_session(
    mode: str = "peer",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    scouting: bool = False,
    config_file: str | None = None,
) -> zenoh.Session:
    """Open a Zenoh session; arguments given here override whatever the config file says.

    The base config is ``config_file`` if given, else the file named by the ``ZENOH_CONFIG``
    environment variable if set, else zenoh's defaults. Then ``mode`` (client|peer|router) is set,
    ``connect``/``listen`` endpoints replace the file's when not None, and multicast scouting is off
    unless ``scouting=True`` (tests and the arena use explicit endpoints; multicast would let two
    test runs, or two arenas on one LAN, join each other). Without a config file, a peer or router
    with no ``listen`` given binds to loopback only, and every mode gets a fast connect retry.

    A client raises ``zenoh.ZError`` at once if no router answers on ``connect``.
    """
    return zenoh.open(make_config(mode, connect, listen, scouting, config_file))


def router_config(listen: list[str] | str, connect: list[str] | str | None = None) -> zenoh.Config:
    """Config of an in-process router listening on ``listen`` (multicast scouting off) and, if
    ``connect`` is given, linking to the routers there (a multi-host mesh: each host's processes
    use their own router, and the routers carry the traffic between hosts)."""
    return make_config(
        "router", connect=None if not connect else _endpoints(connect), listen=_endpoints(listen)
    )


def fifo_priority(priority: int) -> str:
    """SCHED_FIFO ``priority`` for the calling thread and the threads it starts from now on (0:
    leave ordinary scheduling); what it did, for the log. The router's twin of
    ``vehicle.process.realtime``, which the other arena processes use, without its imports."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return "normal scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        return "normal scheduling (SCHED_FIFO not permitted)"
    return f"SCHED_FIFO {priority}"


def run_router(
    listen: list[str] | str,
    stop: threading.Event | None = None,
    *,
    connect: list[str] | str | None = None,
    ready: Callable[[], object] | None = None,
    config_file: str | None = None,
) -> None:
    """Run a Zenoh router (the Python API in router mode, no zenohd) until stopped.

    Blocks until ``stop`` is set or, when called from the main thread, SIGTERM/SIGINT arrives.
    ``ready`` (e.g. ``event.set``) is called once the router listens. ``connect`` links it to other
    routers; it opens whether or not they answer yet and keeps retrying (``connect/retry``), so
    the routers of a mesh can start in any order and a lost link comes back by itself. The session
    is closed on return, which drops every client's link (their liveliness tokens disappear at
    once).
    """
    stop = stop if stop is not None else threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        if config_file is None:
            session = zenoh.open(router_config(listen, connect))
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
    listen: list[str] | str, timeout: float = 10.0
) -> tuple[threading.Thread, threading.Event]:
    """Start :func:`run_router` in a daemon thread; return (thread, stop) once it listens."""
    stop, ready = threading.Event(), threading.Event()
    errors: list[BaseException] = []

    def target() -> None:
        try:
            run_router(listen, stop, ready=ready.set)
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


def command_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for the command channel: newest-wins, lowest latency.

    ``express=True`` sends each message at once instead of batching it; ``Priority.REAL_TIME`` puts
    it ahead of telemetry and state updates on a shared link; ``CongestionControl.DROP`` drops it
    rather than block the 60 Hz loop when the link is congested (a late command is worse than a
    missing one: the next one is 17 ms away and sequence numbers expose the gap).
    """
    return session.declare_publisher(
        key,
        encoding=MSGPACK,
        express=True,
        priority=zenoh.Priority.REAL_TIME,
        congestion_control=zenoh.CongestionControl.DROP,
    )


def data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for the data channel (state updates, events): every message should arrive.

    ``Reliability.RELIABLE`` and ``CongestionControl.BLOCK`` make the sender wait for queue space
    rather than drop; ``Priority.DATA`` (the default priority) keeps it behind commands.
    """
    return session.declare_publisher(
        key,
        encoding=MSGPACK,
        priority=zenoh.Priority.DATA,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


def wait_matching(entity: zenoh.Publisher | zenoh.Querier, timeout: float = 5.0) -> bool:
    """Wait until a publisher (or querier) has a matching subscriber (queryable); True if it does.

    Used at start-up and in tests so the first message is not published into the void while the
    subscription is still propagating. Note ``matching_status`` is an object; ``.matching`` is the
    boolean.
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
    """Subscriber keeping only the newest ``capacity`` samples (a RingChannel).

    For latest-value streams (commands, mocap poses, telemetry for display): a slow reader never
    blocks Zenoh's network thread, old samples are dropped. Drain with :func:`drain_latest` or
    ``try_recv()`` from your own loop.
    """
    return session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))


def queue_subscriber(
    session: zenoh.Session, key: str, capacity: int = 1024
) -> zenoh.Subscriber[zenoh.Handler[zenoh.Sample]]:
    """Subscriber delivering every sample in order (a FifoChannel of ``capacity``).

    For streams where each message matters (events, recording). When the queue is full, Zenoh's
    network thread *blocks* until the reader catches up, stalling every other delivery on that
    session: size ``capacity`` for the worst burst and keep reading.
    """
    return session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))


def drain_latest(sub: zenoh.Subscriber[zenoh.Handler[zenoh.Sample]]) -> zenoh.Sample | None:
    """Return the newest sample waiting on ``sub`` (discarding older ones) or None; never blocks."""
    last = None
    while (sample := sub.try_recv()) is not None:
        last = sample
    return last


# --- liveliness -----------------------------------------------------------------------------------


def declare_alive(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token: it lives as long as the session (and its link) does.

    Keep the returned object referenced; ``undeclare()`` or closing the session withdraws it.
    """
    return session.liveliness().declare_token(key)


def liveliness_subscriber(
    session: zenoh.Session, key: str, history: bool = True, capacity: int = 1024
) -> zenoh.Subscriber[zenoh.Handler[zenoh.Sample]]:
    """Subscribe to tokens appearing (``SampleKind.PUT``) and disappearing (``SampleKind.DELETE``).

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


def _main(argv: list[str] | None = None) -> None:
    import argparse

    parser = argparse.ArgumentParser(description="Run an in-process Zenoh router (no zenohd).")
    parser.add_argument(
        "--listen", "-l", action="append", help=f"endpoint (default {LOOPBACK_ROUTER})"
    )
    parser.add_argument(
        "--connect", "-c", action="append", help="another router's endpoint to link to"
    )
    parser.add_argument("--config", help="zenoh config file (JSON5)")
    args = parser.parse_args(argv)
    listen = args.listen or [LOOPBACK_ROUTER]
    run_router(
        listen,
        connect=args.connect,
        ready=lambda: print("router ready", *listen, flush=True),
        config_file=args.config,
    )


if __name__ == "__main__":
    _main()
