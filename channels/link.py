"""A link model as plain data: delay, jitter, loss and outage of one channel of one vehicle.

The lockstep simulator applies :func:`transit` to its in-flight queues; the live processes apply the
same function to every real message before it reaches Zenoh (:class:`LinkedPublisher`), so a fault
("latency v03 50 ms", "command_loss v03") degrades a real link the way it degrades a simulated one.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vehicle.jit import jit
from vehicle.records import Field, RecordSpec
from vehicle.rng import seed_state, uniform

LINK = RecordSpec(
    "link",
    [
        Field("delay", 0.0, doc="fixed one-way delay, s"),
        Field("jitter", 0.0, doc="extra delay, uniform in [0, jitter], s"),
        Field("loss", 0.0, doc="probability that a message is dropped"),
        Field("down", False, "?", doc="outage: every message is dropped"),
        Field("rng", 1, "u8"),
        Field("rng_has_spare", False, "?"),
        Field("rng_spare", 0.0),
        Field("sent", 0, "i8"),
        Field("dropped", 0, "i8"),
    ],
)


@jit
def transit(link) -> float:
    """Delay for one message in seconds, or -1 if the link drops it."""
    link.sent += 1
    if link.down or (link.loss > 0.0 and uniform(link) <= link.loss):
        link.dropped += 1
        return -1.0
    d = link.delay
    if link.jitter > 0.0:
        d += link.jitter * uniform(link)
    return d


# ------------------------------------------------------------------- the link on a live channel

counter = itertools.count()  # heap order among equal due times


def new_link(seed: int = 0) -> np.ndarray:
    """One LINK record (an array of shape (1,)): no delay, no loss, up."""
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


class Delayed:
    """What delays on the way to ``publisher`` (anything with ``put(payload)``): a heap of
    (due time, order, ...) entries the owner's loop flushes, so no thread and no Zenoh call
    from a callback is needed."""

    def __init__(self, publisher: Any):
        self.publisher = publisher
        self._heap: list[tuple] = []

    @property
    def in_flight(self) -> int:
        return len(self._heap)

    def undeclare(self) -> None:
        self._heap.clear()
        und = getattr(self.publisher, "undeclare", None)
        if und is not None:
            und()


class LinkedPublisher(Delayed):
    """A publisher whose messages cross a LINK model before they are put on the wire.

    It wraps anything with ``put(payload)`` (a Zenoh publisher). Messages with zero delay go out
    at once; delayed ones wait in a heap that the owner's loop flushes with :meth:`pump` (or
    :meth:`LinkSet.pump`).
    """

    def __init__(
        self,
        publisher: Any,
        link: np.ndarray | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        super().__init__(publisher)
        self.link = link if link is not None else new_link()
        self.clock = clock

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
        d = transit(self.link[0])
        if d < 0.0:
            return False
        if d <= 0.0 and not self._heap:
            self.publisher.put(payload)
            return True
        t = (self.clock() if now is None else now) + d
        heapq.heappush(self._heap, (t, next(counter), payload))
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


def warm_up() -> None:
    """Compile (or load) the link model before a live loop first needs it."""

    class _Null:
        def put(self, payload):
            pass

    lp = LinkedPublisher(_Null())
    set_link(lp.link, loss=0.5, delay=0.001)
    lp.put(b"x", 0.0)
    lp.pump(1.0)
