"""`arena dashboard`: serve the browser dashboard of a running arena.

arena dashboard [--connect tcp/127.0.0.1:7447] [--host 127.0.0.1] [--port 8080] [--arena fma]
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from channels.args import UsageError, add_access_options, arena_name, credential, default_connect

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "dashboard",
        help="serve the 3D browser dashboard (viser) with fault controls",
        description="Serve the browser dashboard of a running arena: 3D scene, fleet panel, "
        "vehicle plots and fault injection. Binds to loopback unless --host says otherwise.",
    )
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        default=default_connect(),
        help="Zenoh router endpoint of the arena (default $ARENA_CONNECT, else tcp/127.0.0.1:7447)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="HTTP port (default 8080; 0 = any)")
    p.add_argument("--arena", default="fma", help="arena name (default fma)")
    p.add_argument("--rate", type=float, default=30.0, help="scene update rate, Hz (default 30)")
    add_access_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    arena_name(args.arena)
    if not (0 <= args.port <= 65535):
        raise UsageError(f"--port must be 0..65535, got {args.port}")
    if not (1.0 <= args.rate <= 240.0):
        raise UsageError(f"--rate must be 1..240 Hz, got {args.rate}")
    if args.host not in LOOPBACK_HOSTS:
        print(
            f"arena dashboard: WARNING: serving on {args.host}: the fault controls (occlude, cut "
            "links, kill vehicles) are then open to anyone who can reach this port",
            file=sys.stderr,
        )

    from dashboard.app import Dashboard, open_dashboard_session

    try:
        session = open_dashboard_session(args.connect, credential(args, "operator"))
    except RuntimeError as exc:
        print(f"arena dashboard: error: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    dash = Dashboard(session, arena=args.arena, host=args.host, port=args.port, rate=args.rate)
    try:
        dash.start()
        print(f"arena dashboard: serving {dash.url()} (arena {args.arena})", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        dash.stop()
        session.close()
    return 0
