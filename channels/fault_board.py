"""The faults over Zenoh: every service's :class:`FaultBoard`, and publishing events.

A board subscribes to the fault events of its arena and keeps a :class:`channels.faults.FaultTable`
of the faults in force, polled from the service's own loop (never in a Zenoh callback). Services
that host one with ``serve=True`` answer the queryable ``arena/<arena>/faults`` with the active
list, so a late joiner (a dashboard opened later, a restarted ground station) starts from the
current faults.
"""

from __future__ import annotations

import time

import zenoh

from channels import session as zs
from channels.faults import (
    BadFault,
    Clear,
    Event,
    Fault,
    FaultList,
    FaultTable,
    decode_event,
    decode_list,
    encode,
    event_key,
    events_key,
    list_key,
    make_clear,
    make_fault,
)


class FaultBoard:
    """A service's view of the faults: subscribes to events, polls from its own loop.

    ``serve=True`` also answers the listing queryable (drained in :meth:`poll`, never in a Zenoh
    callback). On start it asks any other board for the current list (late joiner).
    """

    def __init__(self, session, arena: str, serve: bool = False, fetch: bool = True):
        self.session = session
        self.arena = arena
        self.table = FaultTable()
        self.rejected = 0
        self._sub = session.declare_subscriber(events_key(arena), zenoh.handlers.FifoChannel(256))
        self._q = (
            session.declare_queryable(list_key(arena), zenoh.handlers.FifoChannel(64))
            if serve
            else None
        )
        if fetch:
            for f in fetch_faults(session, arena, timeout=0.5):
                self.table.apply(f)

    def poll(self) -> bool:
        """Drain events and queries; True if the active set changed."""
        v0 = self.table.version
        while True:
            s = self._sub.try_recv()
            if s is None:
                break
            try:
                self.table.apply(decode_event(s.payload.to_bytes()))
            except BadFault:
                self.rejected += 1
        self.table.expire()
        if self._q is not None:
            while True:
                q = self._q.try_recv()
                if q is None:
                    break
                body = encode(FaultList(faults=self.table.active(), t=time.time()))
                try:
                    q.reply(list_key(self.arena), body)
                except Exception:  # the asker has gone: nothing to do
                    pass
                finally:
                    q.drop()
        return self.table.version != v0

    def close(self) -> None:
        for h in (self._sub, self._q):
            if h is not None:
                try:
                    h.undeclare()
                except Exception:
                    pass


def fetch_faults(session, arena: str, timeout: float = 1.0) -> list[Fault]:
    """The union of the active lists of every board that answers (late-joiner view)."""
    out: dict[str, Fault] = {}
    now = time.time()
    try:
        replies = session.get(list_key(arena), timeout=timeout)
        for rep in replies:
            if rep.ok is None:
                continue
            try:
                lst = decode_list(rep.ok.payload.to_bytes())
            except BadFault:
                continue
            for f in lst.faults:
                if now < f.t + f.duration:
                    out[f.id] = f
    except Exception:
        return list(out.values())
    return list(out.values())


def publish(session, arena: str, ev: Event, wait: float = 0.0) -> bool:
    """Put one fault event (reliable, blocking on congestion: a fault must not be lost).

    ``wait`` > 0 (a freshly opened session, as in the CLI) first waits up to that long for a
    subscriber to match, so the event is not put before the routes exist; False if none did.
    """
    pub = session.declare_publisher(
        event_key(arena, ev),
        encoding=zs.MSGPACK,
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.INTERACTIVE_HIGH,
        reliability=zenoh.Reliability.RELIABLE,
    )
    try:
        matched = zs.wait_matching(pub, wait) if wait > 0 else True
        pub.put(encode(ev))
    finally:
        pub.undeclare()
    return matched


def inject(
    session, arena: str, kind: str, target: str = "", duration: float | None = None, **kw
) -> Fault:
    """Build, validate and publish a fault; returns it (its ``id`` clears it)."""
    f = make_fault(kind, target, duration, **kw)
    publish(session, arena, f)
    return f


def clear(
    session, arena: str, kind: str = "", target: str = "", fault_id: str = "", source: str = "cli"
) -> Clear:
    c = make_clear(kind, target, fault_id, source)
    publish(session, arena, c)
    return c
