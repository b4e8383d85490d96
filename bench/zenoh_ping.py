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

``--one-way`` measures what the fleet's command latency measures, the same way, so the two can be
compared: the sender is set up as the ground station (``channels.session.open_session``, a
client through the router, and ``channels.session.command_publisher``: REAL_TIME, DROP, not
express) and stamps each :class:`channels.messages.Command` with ``sent_ns = time.time_ns()``
before encoding it (98 B on the wire, as the ground station's); the receiver is set up as the
vehicle process and takes ``time.time_ns() - sent_ns`` once the command is decoded. Both
processes take SCHED_FIFO as the fleet's do (``channels.runtime.realtime``, ``ARENA_RT_PRIORITY=0``
turns it off). ``--rate`` sends at the fleet's 60 Hz per vehicle (default) rather than back to
back, since an idle link's wake-ups are part of what a command pays; ``--rate 0`` is a ping-pong
instead (the receiver echoes each command, the sender waits for the echo before the next), the
hot path, still timed one way at the receiver. The receiver's handler:

* ``callback`` (default): on Zenoh's network thread as the sample arrives, as the vehicle
  process's command subscriber does (its ``receive_command`` runs there): **publish -> accept**;
* ``poll``: a RingChannel drained by an 800 Hz loop, as the vehicle's step loop did before:
  **publish -> the next 1.25 ms step**, which adds the wait for that step.

    .venv/bin/python bench/zenoh_ping.py --one-way [-n 1200] [--rate 60] [--handler callback|poll]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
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


# --- one-way, as the fleet's command channel ---------------------------------------------------


def _fleet_priority() -> str:
    from channels.runtime import realtime, rt_priority

    return realtime(rt_priority() // 2)  # as the vehicle and the ground station, before the session


def _command_pub(session, key: str, express: bool):
    """The fleet's command publisher, or the same QoS with ``express`` (written inline by the
    putting thread instead of by Zenoh's tx task)."""
    from channels import session as zs

    return zs.command_publisher(session, key, express=express)


def receiver(endpoint: str, mode: str, handler: str, express: bool, n: int, ready, out) -> None:
    """The vehicle's side: decode each Command and record now - sent_ns (ns)."""
    import zenoh

    from channels import messages
    from channels import session as live
    from channels.runtime import realtime, rt_priority
    from vehicle.host import DT

    sched = _fleet_priority()
    lat: list[int] = []
    with live.open_session(mode, connect=[endpoint]) as s:
        Command, decode = messages.Command, messages.decode
        if handler == "callback":
            import threading

            done = threading.Event()
            echo = _command_pub(s, PONG, express)  # ping-pong (--rate 0): the sender waits

            def on_cmd(sample) -> None:
                payload = sample.payload.to_bytes()
                if payload == STOP:  # the sender is done (some may have been dropped)
                    done.set()
                    return
                c = decode(payload, Command)
                lat.append(time.time_ns() - c.sent_ns)
                echo.put(payload)
                if len(lat) >= n:
                    done.set()

            sub = s.declare_subscriber(PING, zenoh.handlers.Callback(on_cmd, indirect=False))
            ready.set()
            done.wait(600)
        else:
            sub = s.declare_subscriber(PING, zenoh.handlers.RingChannel(64))
            ready.set()
            realtime(rt_priority())  # the step loop's own priority
            t0, k, stopped = time.monotonic(), 0, False
            while len(lat) < n and not stopped:
                k += 1
                deadline = t0 + k * DT
                now = time.monotonic()
                if now < deadline:
                    time.sleep(deadline - now)
                elif now - deadline > 0.02:
                    t0 = time.monotonic() - k * DT
                while (smp := sub.try_recv()) is not None:
                    payload = smp.payload.to_bytes()
                    if payload == STOP:
                        stopped = True
                        break
                    c = decode(payload, Command)
                    lat.append(time.time_ns() - c.sent_ns)
        sub.undeclare()
    out.put(("ok", lat[:n], sched))


def sender(endpoint: str, mode: str, express: bool, rate: float, n: int, warmup: int, out) -> None:
    """The ground station's side: Command with sent_ns = time.time_ns(), encoded, put."""
    from channels import messages
    from channels import session as live
    from channels import session as zs

    sched = _fleet_priority()
    with live.open_session(mode, connect=[endpoint]) as s:
        pub = _command_pub(s, PING, express)
        pingpong = rate <= 0
        # only a ping-pong listens to the echoes (an unread FIFO would block Zenoh's thread)
        echoes = zs.queue_subscriber(s, PONG, capacity=16) if pingpong else None
        if not zs.wait_matching(pub, timeout=10.0):
            out.put(("error", "receiver never subscribed", sched))
            return
        period = 1.0 / rate if rate > 0 else 0.0
        t0 = time.monotonic()
        seq0 = int(time.time() * 1000)
        for i in range(warmup + n):
            if period:
                deadline = t0 + i * period
                now = time.monotonic()
                if now < deadline:
                    time.sleep(deadline - now)
            c = messages.Command(
                seq=seq0 + i, c=9.81, p=0.01, q=-0.02, r=0.003, mocap_ok=True,
                sent_ns=time.time_ns(),
            )  # fmt: skip
            pub.put(messages.encode(c))
            if echoes is not None:
                echoes.recv()  # blocking: the parent's timeout guards a lost echo
        time.sleep(0.1)
        for _ in range(3):
            pub.put(STOP)
            time.sleep(0.01)
        size = len(messages.encode(c))
    out.put(("sent", size, sched))


def one_way(
    endpoint: str, mode: str, handler: str, rate: float, n: int, warmup: int, express: bool = False
) -> dict:
    """Run sender and receiver processes; the receiver's latencies (ms) after the warm-up."""
    ctx = mp.get_context("spawn")
    ready, out_rx, out_tx = ctx.Event(), ctx.Queue(), ctx.Queue()
    rx = ctx.Process(
        target=receiver, args=(endpoint, mode, handler, express, warmup + n, ready, out_rx)
    )
    rx.start()
    tx = None
    try:
        if not ready.wait(60):
            raise SystemExit("receiver did not start")
        tx = ctx.Process(target=sender, args=(endpoint, mode, express, rate, n, warmup, out_tx))
        tx.start()
        status, size, tx_sched = out_tx.get(timeout=600)
        if status != "sent":
            raise SystemExit(size)
        status, lat, rx_sched = out_rx.get(timeout=60)
    finally:
        for p in (rx, tx):
            if p is not None:
                p.join(5)
                if p.is_alive():
                    p.terminate()
    ms = np.asarray(lat[warmup:], dtype=float) / 1e6
    return {"ms": ms, "size": size, "sched": (tx_sched, rx_sched)}


def print_one_way(label: str, r: dict) -> None:
    ms = r["ms"]
    p50, p99, mx = np.percentile(ms, 50), np.percentile(ms, 99), ms.max()
    print(
        f"  {label:<34} p50 {p50:.3f} ms   p99 {p99:.3f} ms   max {mx:.3f} ms   (n={ms.size})",
        flush=True,
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=2000, help="measured round trips")
    ap.add_argument("--warmup", type=int, default=500, help="unmeasured round trips first")
    ap.add_argument("--mode", choices=("client", "peer"), default="client")
    ap.add_argument("--size", type=int, default=64, help="payload bytes (msgpack bin)")
    ap.add_argument("--command", action="store_true", help="send an encoded messages.Command")
    ap.add_argument("--no-express", dest="express", action="store_false")
    ap.add_argument("--router", choices=("thread", "process"), default="thread")
    ap.add_argument(
        "--router-rt",
        action="store_true",
        help="--router process under SCHED_FIFO (chrt), as `arena router` runs",
    )
    ap.add_argument("--one-way", action="store_true", help="as the fleet's command channel")
    ap.add_argument(
        "--express-cmd", action="store_true", help="--one-way: express publishers (not the fleet's)"
    )
    ap.add_argument("--rate", type=float, default=60.0, help="--one-way: Hz (0: back to back)")
    ap.add_argument(
        "--handler",
        choices=("callback", "poll", "both"),
        default="both",
        help="--one-way: receive on arrival (callback), or at an 800 Hz loop's steps (poll)",
    )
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
        rt = os.environ.get("ARENA_RT_PRIORITY", "10")
        chrt = ["chrt", "-f", str(max(1, int(rt) // 2))] if args.router_rt and rt != "0" else []
        router_proc = subprocess.Popen(
            [*chrt, sys.executable, "-m", "channels.session", "--listen", endpoint],
            stdout=subprocess.PIPE,
            text=True,
        )
        if not router_proc.stdout.readline().startswith("router ready"):
            raise SystemExit("router process failed to start")
    t_router = time.perf_counter() - t0

    if args.one_way:
        try:
            handlers = ("callback", "poll") if args.handler == "both" else (args.handler,)
            if args.rate <= 0:
                handlers = ("callback",)  # only the callback receiver echoes
            results = {
                h: one_way(endpoint, args.mode, h, args.rate, args.n, args.warmup, args.express_cmd)
                for h in handlers
            }
        finally:
            if stop is not None:
                stop.set()
            if router_proc is not None:
                router_proc.terminate()
                router_proc.wait(10)
        first = next(iter(results.values()))
        print(
            f"zenoh one-way, as the command channel: {first['size']} B Command, "
            f"{args.rate:g} Hz, {args.mode} sessions, express={args.express_cmd}, "
            f"router {args.router}"
            f"{' SCHED_FIFO' if args.router_rt else ''}, "
            f"scheduling sender/receiver: {' / '.join(first['sched'])}; "
            f"load average {os.getloadavg()[0]:.2f}"
        )
        names = {
            "callback": "publish -> on arrival (callback)",
            "poll": "publish -> next 800 Hz step",
        }
        for h, r in results.items():
            print_one_way(names[h], r)
        return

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
