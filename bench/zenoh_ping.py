"""Bare Zenoh ping-pong between two OS processes on loopback, through a router this script opens.

The router is a Zenoh session in router mode (in this process by default, or a third process with
``--router process``); ping and pong are two processes started with the ``spawn`` method (a fresh
interpreter each, so no Zenoh session ever crosses a fork). Ping publishes a msgpack payload of
``--size`` bytes on ``bench/ping``; pong republishes it on ``bench/pong``; ping times each round
trip with ``perf_counter_ns`` after a warm-up and prints p50/p99/max and the one-way estimate
(RTT/2). Both sides use :func:`channels.session.command_publisher` (express, REAL_TIME, DROP)
unless ``--no-express``, and a FIFO channel handler drained with blocking ``recv()``.

With ``--mode client`` (default) every message crosses the router (two hops each way). With
``--mode peer`` the router only introduces the two peers (gossip) and data flows over their direct
link, which is what the fleet gets in peer mode.

    .venv/bin/python bench/zenoh_ping.py [-n 2000] [--warmup 500] [--mode client|peer]
                                         [--size 64 | --command] [--router thread|process]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import socket
import subprocess
import sys
import time

import msgspec
import numpy as np

PING, PONG, STOP = "bench/ping", "bench/pong", b"stop"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_payload(size: int, command: bool) -> bytes:
    if command:
        from channels import messages

        msg = messages.Command(
            seq=123456, c=9.81, p=0.1, q=-0.2, r=0.05, mocap_ok=True, sent_ns=time.monotonic_ns()
        )
        return messages.encode(msg)
    # a msgpack bin object of exactly `size` bytes (2-byte header + body)
    return msgspec.msgpack.encode(bytes(max(size - 2, 0)))


def _publisher(session, key: str, express: bool):
    from channels import session as zs

    if express:
        return zs.command_publisher(session, key)
    return session.declare_publisher(key)


def pong(endpoint: str, mode: str, express: bool, ready) -> None:
    from channels import session as zs

    with zs.open_session(mode, connect=[endpoint]) as s:
        sub = zs.queue_subscriber(s, PING, capacity=16)
        pub = _publisher(s, PONG, express)
        ready.set()
        while True:
            sample = sub.recv()
            payload = sample.payload.to_bytes()
            if payload == STOP:
                return
            pub.put(payload)


def ping(endpoint: str, mode: str, express: bool, n: int, warmup: int, payload: bytes, out) -> None:
    from channels import session as zs

    with zs.open_session(mode, connect=[endpoint]) as s:
        sub = zs.queue_subscriber(s, PONG, capacity=16)
        pub = _publisher(s, PING, express)
        if not zs.wait_matching(pub, timeout=10.0):
            out.put(("error", "pong never subscribed"))
            return
        for _ in range(warmup):
            pub.put(payload)
            sub.recv()
        rtt = np.empty(n, dtype=np.int64)
        for i in range(n):
            t0 = time.perf_counter_ns()
            pub.put(payload)
            sub.recv()
            rtt[i] = time.perf_counter_ns() - t0
        pub.put(STOP)
        time.sleep(0.05)  # let STOP leave before the session closes
        out.put(("ok", rtt.tolist()))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=2000, help="measured round trips")
    ap.add_argument("--warmup", type=int, default=500, help="unmeasured round trips first")
    ap.add_argument("--mode", choices=("client", "peer"), default="client")
    ap.add_argument("--size", type=int, default=64, help="payload bytes (msgpack bin)")
    ap.add_argument("--command", action="store_true", help="send an encoded messages.Command")
    ap.add_argument("--no-express", dest="express", action="store_false")
    ap.add_argument("--router", choices=("thread", "process"), default="thread")
    args = ap.parse_args(argv)

    from channels import session as zs

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    payload = make_payload(args.size, args.command)
    router_proc = None
    stop = None
    t0 = time.perf_counter()
    if args.router == "thread":
        _, stop = zs.start_router_thread([endpoint])
    else:
        router_proc = subprocess.Popen(
            [sys.executable, "-m", "channels.session", "--listen", endpoint],
            stdout=subprocess.PIPE,
            text=True,
        )
        if not router_proc.stdout.readline().startswith("router ready"):
            raise SystemExit("router process failed to start")
    t_router = time.perf_counter() - t0

    ctx = mp.get_context("spawn")
    ready, out = ctx.Event(), ctx.Queue()
    p_pong = ctx.Process(target=pong, args=(endpoint, args.mode, args.express, ready))
    p_pong.start()
    try:
        if not ready.wait(30):
            raise SystemExit("pong process did not start")
        p_ping = ctx.Process(
            target=ping,
            args=(endpoint, args.mode, args.express, args.n, args.warmup, payload, out),
        )
        p_ping.start()
        status, result = out.get(timeout=120)
        p_ping.join(10)
        p_pong.join(10)
    finally:
        for p in (p_pong,):
            if p.is_alive():
                p.terminate()
        if stop is not None:
            stop.set()
        if router_proc is not None:
            router_proc.terminate()
            router_proc.wait(10)
    if status != "ok":
        raise SystemExit(result)

    rtt_ms = np.asarray(result, dtype=float) / 1e6
    p50, p99, mx = np.percentile(rtt_ms, 50), np.percentile(rtt_ms, 99), rtt_ms.max()
    print(
        f"zenoh ping: {args.n} round trips after {args.warmup} warm-up, {len(payload)} B payload, "
        f"mode={args.mode}, express={args.express}, router={args.router} "
        f"(router up in {t_router * 1e3:.1f} ms)"
    )
    print(f"  RTT      p50 {p50:.3f} ms   p99 {p99:.3f} ms   max {mx:.3f} ms")
    print(f"  one-way  p50 {p50 / 2:.3f} ms   p99 {p99 / 2:.3f} ms   (RTT/2 estimate)")


if __name__ == "__main__":
    main()
