"""The faults over Zenoh: every service's :class:`FaultBoard`, and publishing events.

A board subscribes to the fault events of its arena and keeps a :class:`channels.faults.FaultTable`
of the faults in force, polled from the service's own loop (never in a Zenoh callback). It believes
an event only through a :class:`channels.faults.Receiver`, against the vehicles whose liveliness
tokens it sees. Services that host one with ``serve=True`` answer the queryable
``arena/<arena>/faults`` with the active list, so a late joiner (a dashboard opened later, a
restarted ground station) starts from the current faults.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import zenoh

from channels import keys
from channels import session as zs
from channels.faults import (
    BadFault,
    Clear,
    Event,
    Fault,
    FaultList,
    FaultTable,
    Receiver,
    check_fault,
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
    callback). On start it asks any other board for the current list (late joiner). ``local``
    says which vehicles of this very process are alive (a vehicle host's own tokens); the others
    are known by their liveliness tokens. ``name`` labels its log lines.
    """

    def __init__(
        self,
        session,
        arena: str,
        serve: bool = False,
        fetch: bool = True,
        local: Callable[[str], bool] | None = None,
        name: str = "",
    ):
        self.session = session
        self.arena = arena
        self.table = FaultTable()
        self.vehicles: set[str] = set()  # alive, by their tokens
        self._local = local
        label = f"arena {name}: " if name else "arena: "
        self.receiver = Receiver(arena, log=lambda text: print(label + text, file=sys.stderr))
        # a ring: a flood of events must never block the session's other traffic
        self._sub = session.declare_subscriber(events_key(arena), zenoh.handlers.RingChannel(256))
        self._alive = zs.liveliness_subscriber(session, keys.alive(arena, "vehicle", "*"))
        self._q = (
            session.declare_queryable(list_key(arena), zenoh.handlers.FifoChannel(64))
            if serve
            else None
        )
        if fetch:
            for f in fetch_faults(session, arena, timeout=0.5, local=self._local):
                self.table.apply(f)

    @property
    def rejected(self) -> int:
        return self.receiver.rejected + self.table.full

    def live(self, vid: str) -> bool:
        """Is vehicle ``vid`` alive in the arena (a fault may target it)?"""
        return vid in self.vehicles or (self._local is not None and self._local(vid))

    def poll(self) -> bool:
        """Drain events and queries; True if the active set changed."""
        v0 = self.table.version
        zs.track_alive(self._alive, self.arena, self.vehicles)
        now = time.time()
        while (s := self._sub.try_recv()) is not None:
            ev = self.receiver.accept(s.key_expr, s.payload.to_bytes(), now, self.live)
            if ev is not None:
                self.table.apply(ev)
        self.table.expire(now)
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
        for h in (self._sub, self._alive, self._q):
            if h is not None:
                try:
                    h.undeclare()
                except Exception:
                    pass


def fetch_faults(
    session, arena: str, timeout: float = 1.0, local: Callable[[str], bool] | None = None
) -> list[Fault]:
    """The union of the active lists of every board that answers (late-joiner view); a fault
    :func:`channels.faults.check_fault` refuses is left out. Its target must be alive now: the
    vehicle tokens are asked for first (a fresh subscription would not have heard them yet), and
    ``local`` names this process's own vehicles."""
    out: dict[str, Fault] = {}
    found = zs.alive_keys(session, keys.alive(arena, "vehicle", "*"), timeout)
    vehicles = {keys.parse_alive(k)[1] for k in found}

    def live(vid: str) -> bool:
        return vid in vehicles or (local is not None and local(vid))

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
                try:
                    check_fault(f, now, live, issued=False)
                except BadFault:
                    continue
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
