"""A link model inside the live transport: channels.link LINK records applied on the sender side.

The lockstep simulator delays and drops messages in its queues with :func:`channels.link.transit`;
the live fleet runs the same function on every real message before it reaches Zenoh, so a fault
("latency v03 50 ms", "cmd-cut v03") degrades a real link the way it degrades a simulated one.

A :class:`LinkedPublisher` wraps anything with ``put(payload)`` (a Zenoh publisher). Messages with
zero delay go out at once; delayed ones wait in a heap that the owner's loop flushes with
:meth:`LinkedPublisher.pump` (or :meth:`LinkSet.pump` for all links of a process), so no thread and
no Zenoh call from a callback is needed.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from channels import keys

_counter = itertools.count()


def new_link(seed: int = 0) -> np.ndarray:
    """One LINK record (an array of shape (1,)): no delay, no loss, up."""
    from channels.link import LINK  # numba is imported only by processes that move messages
    from vehicle.rng import seed_state

    link = LINK.new(1)
    link["rng"][0] = seed_state(int(seed) & 0x7FFFFFFF, 7)
    return link


def set_link(
    link: np.ndarray,
    *,
    delay: float | None = None,
    jitter: float | None = None,
    loss: float | None = None,
    down: bool | None = None,
) -> None:
    """Change a link's degradation; None leaves a field as it is."""
    if delay is not None:
        link["delay"][0] = max(0.0, float(delay))
    if jitter is not None:
        link["jitter"][0] = max(0.0, float(jitter))
    if loss is not None:
        link["loss"][0] = min(1.0, max(0.0, float(loss)))
    if down is not None:
        link["down"][0] = bool(down)


def reset_link(link: np.ndarray) -> None:
    set_link(link, delay=0.0, jitter=0.0, loss=0.0, down=False)


def degraded(link: np.ndarray) -> bool:
    r = link[0]
    return bool(r["down"] or r["loss"] > 0.0 or r["delay"] > 0.0 or r["jitter"] > 0.0)


class LinkedPublisher:
    """A publisher whose messages cross a LINK model before they are put on the wire."""

    def __init__(
        self,
        publisher: Any,
        link: np.ndarray | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.publisher = publisher
        self.link = link if link is not None else new_link()
        self.clock = clock
        self._heap: list[tuple[float, int, bytes]] = []

    @property
    def sent(self) -> int:
        return int(self.link["sent"][0])

    @property
    def dropped(self) -> int:
        return int(self.link["dropped"][0])

    def put(self, payload: bytes, now: float | None = None) -> bool:
        """Send (or schedule, or drop) one message; False if the link dropped it."""
        if not degraded(self.link):
            # an ideal link: skip the model call (it would only count the message)
            self.link["sent"][0] += 1
            self.publisher.put(payload)
            return True
        from channels.link import transit

        d = transit(self.link[0])
        if d < 0.0:
            return False
        if d <= 0.0 and not self._heap:
            self.publisher.put(payload)
            return True
        t = (self.clock() if now is None else now) + d
        heapq.heappush(self._heap, (t, next(_counter), payload))
        return True

    def pump(self, now: float | None = None) -> int:
        """Put every delayed message that is due; the number sent."""
        if not self._heap:
            return 0
        now = self.clock() if now is None else now
        n = 0
        while self._heap and self._heap[0][0] <= now:
            _, _, payload = heapq.heappop(self._heap)
            if self.link["down"][0]:
                self.link["dropped"][0] += 1  # cut while in flight
                continue
            self.publisher.put(payload)
            n += 1
        return n

    @property
    def in_flight(self) -> int:
        return len(self._heap)

    def undeclare(self) -> None:
        self._heap.clear()
        und = getattr(self.publisher, "undeclare", None)
        if und is not None:
            und()


class LinkSet:
    """The links of one process, keyed by (vehicle id, channel): what fault events act on."""

    def __init__(self):
        self.pubs: dict[tuple[str, str], LinkedPublisher] = {}

    def add(self, vid: str, channel: str, pub: LinkedPublisher) -> LinkedPublisher:
        self.pubs[(vid, channel)] = pub
        return pub

    def get(self, vid: str, channel: str) -> LinkedPublisher | None:
        return self.pubs.get((vid, channel))

    def remove(self, vid: str) -> None:
        for key in [k for k in self.pubs if k[0] == vid]:
            self.pubs.pop(key).undeclare()

    def pump(self, now: float | None = None) -> int:
        return sum(p.pump(now) for p in self.pubs.values())


# ------------------------------------------------------------------- session and key adapters
# The live processes reach Zenoh through these few names, built on channels.session (the project's
# session factory and QoS helpers) and channels.keys (the key schema). What they add: a client
# session that waits a bounded time for its router instead of failing at once, and a
# drop-on-congestion "stream" publisher for the high-rate latest-value streams (truth, mocap poses,
# telemetry), which must never block an 800 Hz loop.

CONNECT_TIMEOUT_MS = 10_000


def open_session(connect=None, listen=None, mode: str = "client", timeout_ms: int | None = None):
    """A client session (everything through the router: a dead router is a dead link, the
    fail-safe's business) that waits up to 10 s for the router and reconnects after a restart."""
    import json

    import zenoh

    from channels import session as zs

    if mode == "router":
        return zenoh.open(zs.router_config(listen))
    cfg = zs.make_config(mode, connect=connect, listen=listen)
    if mode == "client":
        cfg.insert_json5("connect/timeout_ms", json.dumps(timeout_ms or CONNECT_TIMEOUT_MS))
    return zenoh.open(cfg)


def cmd_key(arena: str, vid: str) -> str:
    return keys.cmd(arena, vid)


def update_key(arena: str, vid: str) -> str:
    return keys.update(arena, vid)


def truth_key(arena: str, vid: str) -> str:
    return keys.truth(arena, vid)


def telemetry_key(arena: str, vid: str) -> str:
    return keys.telemetry(arena, vid)


def pose_key(arena: str, vid: str) -> str:
    return keys.mocap(arena, vid)


def truth_batch_key(arena: str, source: str) -> str:
    return keys.batch(arena, source, "truth")


def pose_batch_key(arena: str) -> str:
    return keys.batch(arena, keys.MOCAP_SOURCE, "mocap")


def matching(publisher) -> bool:
    """True when some subscriber matches this publisher (a ~1-2 us query: poll it at a few Hz,
    not per message); True as well if the publisher cannot tell."""
    try:
        return bool(publisher.matching_status.matching)
    except Exception:
        return True


def alive_key(arena: str, vid: str, role: str = "vehicle") -> str:
    return keys.alive(arena, role, vid)


def command_publisher(session, key: str, express: bool = False):
    """Command channel: real-time priority, dropped (never queued) on congestion.

    Not ``express`` (the argument is for benchmarks): measured here, an express put costs the
    calling Python thread 80-170 us (the write happens inline) against ~10 us for a queued one,
    and the one-way latency of the two is the same over loopback (bench/zenoh_ping.py --one-way
    [--express-cmd]: p50 0.29 / 0.30 ms in a ping-pong, 0.60 / 0.77 ms at 60 Hz), since Zenoh's tx
    task sends a batch as soon as it is woken. With 50 vehicles at 60 Hz the ground station would
    spend a whole core in express puts.
    """
    import zenoh

    from channels import session as zs

    return session.declare_publisher(
        key,
        encoding=zs.MSGPACK,
        express=express,
        priority=zenoh.Priority.REAL_TIME,
        congestion_control=zenoh.CongestionControl.DROP,
    )


def data_publisher(session, key: str):
    """Data channel (state updates): reliable."""
    from channels import session as zs

    return zs.data_publisher(session, key)


def stream_publisher(session, key: str, express: bool = False):
    """Latest-value streams (truth, poses, telemetry): dropped under congestion, never blocking.

    Not express by default: an express put costs the caller ~8x more for no latency gain here
    (see :func:`command_publisher`)."""
    import zenoh

    from channels import session as zs

    return session.declare_publisher(
        key,
        encoding=zs.MSGPACK,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.DATA_HIGH,
        express=express,
    )


def declare_alive(session, arena: str, vid: str, role: str = "vehicle"):
    from channels import session as zs

    return zs.declare_alive(session, alive_key(arena, vid, role))
