"""Rows of many vehicles sent as one message, each row across its own vehicle's link model.

A batched key (channels.keys.batch) carries one message per tick for all the vehicles of one
vehicle process, but a fault or an impairment is per vehicle and per channel: a command-link cut
of v03 must drop v03's rows only. :class:`BatchSender` applies each vehicle's LINK
(channels.link.transit) to its row, as :class:`channels.link.LinkedPublisher` does to a whole
message: a row with no delay goes out in this tick's message, a delayed one waits and joins the
first message due after its arrival time, a dropped one is counted on its vehicle's link.
Rows delayed together (made in one tick) go out together, in a message of their own that says
when they were made, so that a receiver measuring publish-to-use latency sees the delay.
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from channels.link import Delayed, counter, degraded, transit


class BatchSender(Delayed):
    """Collects ``(id, row)`` pairs over one tick and puts them as one message at :meth:`flush`.

    ``build(ids, rows, made_ns)`` makes the payload of rows made at ``made_ns`` (the wall clock,
    ns); ``publisher`` has ``put(payload)`` (a Zenoh publisher). Each :meth:`add` passes the
    row's own link (a LINK record array of one, as channels.link.new_link makes), whose
    ``sent`` and ``dropped`` counters it keeps."""

    def __init__(self, publisher: Any, build: Callable[[list[str], list, int], bytes]):
        super().__init__(publisher)  # heap entries: (due, order, made_ns, id, row, link)
        self.build = build
        self.ids: list[str] = []
        self.rows: list = []
        self._made_ns = 0  # when this tick's delayed rows were made (one stamp per tick)

    def add(self, vid: str, row: Any, link: np.ndarray, now: float) -> bool:
        """Queue ``row`` for ``vid`` across ``link`` at ``now``; False if the link dropped it."""
        if not degraded(link):
            link["sent"][0] += 1
            self.ids.append(vid)
            self.rows.append(row)
            return True
        d = transit(link[0])
        if d < 0.0:
            return False
        if d <= 0.0:
            self.ids.append(vid)
            self.rows.append(row)
        else:
            if not self._made_ns:
                self._made_ns = time.time_ns()
            heapq.heappush(self._heap, (now + d, next(counter), self._made_ns, vid, row, link))
        return True

    def flush(self, now: float) -> int:
        """Put this tick's rows and the delayed ones now due as one message; the rows sent."""
        self._made_ns = 0
        n = len(self.ids)
        if n:
            self.publisher.put(self.build(self.ids, self.rows, time.time_ns()))
            self.ids, self.rows = [], []
        heap = self._heap
        late: dict[int, tuple[list, list]] = {}  # made_ns -> the due rows made then
        while heap and heap[0][0] <= now:
            _, _, made_ns, vid, row, link = heapq.heappop(heap)
            if link["down"][0]:
                link["dropped"][0] += 1  # cut while in flight
                continue
            ids, rows = late.setdefault(made_ns, ([], []))
            ids.append(vid)
            rows.append(row)
            n += 1
        for made_ns, (ids, rows) in late.items():
            self.publisher.put(self.build(ids, rows, made_ns))
        return n
