"""One fault-injection API for the live fleet, used by the CLI (`arena inject`), campaigns and the
dashboard alike.

A fault is a typed, versioned event published on ``arena/<arena>/fault/<kind>/<target>``; it holds
for ``duration`` seconds (from its wall-clock time ``t``) or until an explicit clear. Every service
keeps a :class:`FaultTable` of the active faults and derives its own state from it (level-based, so
a late or repeated event is harmless):

=============  ===========  =====================================================================
kind           target       effect (who applies it)
=============  ===========  =====================================================================
mocap-outage   (all)        no frame for any vehicle (mocap service: MOCAP_STATE.outage)
mocap-crash    (all)        the mocap service publishes nothing at all
occlude        vehicle id   no frame for that vehicle (mocap service: MOCAP_STATE.visible)
cmd-cut        vehicle id   command link down (offboard's command publisher, LINK.down)
data-cut       vehicle id   data link down both ways: updates (offboard) and telemetry (vehicle)
latency        vehicle id   LINK.delay / jitter on its cmd (or data, or both) link
loss           vehicle id   LINK.loss on its cmd (or data, or both) link
kill           vehicle id   power cut (vehicle process): it falls, no telemetry, no token;
                            cleared or expired, it powers on again on the floor below
=============  ===========  =====================================================================

Services that host a :class:`FaultBoard` with ``serve=True`` answer the queryable
``arena/<arena>/faults`` with the active list, so a late joiner (a dashboard opened later, a
restarted offboard) starts from the current faults.
"""

from __future__ import annotations

import math
import time
import uuid
from dataclasses import dataclass, field
from typing import Annotated, Literal

import msgspec

from channels import keys
from channels.messages import Id

FAULT_SCHEMA = 1

KINDS = (
    "mocap-outage",
    "mocap-crash",
    "occlude",
    "cmd-cut",
    "data-cut",
    "latency",
    "loss",
    "kill",
)
GLOBAL_KINDS = frozenset({"mocap-outage", "mocap-crash"})
SOURCES = ("cli", "dashboard", "campaign", "test")

Kind = Literal[
    "mocap-outage", "mocap-crash", "occlude", "cmd-cut", "data-cut", "latency", "loss", "kill"
]
Target = Annotated[str, msgspec.Meta(max_length=64, pattern=r"^[A-Za-z0-9_\-]*$")]
Duration = Annotated[float, msgspec.Meta(gt=0.0)]
Delay = Annotated[float, msgspec.Meta(ge=0.0, le=10.0)]
Prob = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]


class Fault(msgspec.Struct, frozen=True, tag="fault"):
    """Set one fault: ``kind`` on ``target`` ("" = the whole arena) for ``duration`` seconds."""

    id: Id
    kind: Kind
    target: Target = ""
    duration: Duration = math.inf  # s; inf holds until cleared
    delay: Delay = 0.0  # latency: added one-way delay, s
    jitter: Delay = 0.0  # latency: extra uniform delay in [0, jitter], s
    loss: Prob = 0.0  # loss: drop probability
    link: Literal["cmd", "data", "both"] = "cmd"  # latency / loss: which link
    source: Literal["cli", "dashboard", "campaign", "test"] = "cli"
    t: float = 0.0  # wall-clock time of issue (time.time()), s
    schema: Annotated[int, msgspec.Meta(ge=FAULT_SCHEMA, le=FAULT_SCHEMA)] = FAULT_SCHEMA


class Clear(msgspec.Struct, frozen=True, tag="clear"):
    """Clear faults: one by ``id``, or every fault matching ``kind``/``target`` ("" = any)."""

    id: str = ""
    kind: str = ""
    target: Target = ""
    source: Literal["cli", "dashboard", "campaign", "test"] = "cli"
    t: float = 0.0
    schema: Annotated[int, msgspec.Meta(ge=FAULT_SCHEMA, le=FAULT_SCHEMA)] = FAULT_SCHEMA


class FaultList(msgspec.Struct, frozen=True, tag="faults"):
    """Reply of the ``faults`` queryable: every active fault."""

    faults: list[Fault]
    t: float = 0.0
    schema: Annotated[int, msgspec.Meta(ge=FAULT_SCHEMA, le=FAULT_SCHEMA)] = FAULT_SCHEMA


Event = Fault | Clear
_enc = msgspec.msgpack.Encoder()
_dec_event = msgspec.msgpack.Decoder(Event)
_dec_list = msgspec.msgpack.Decoder(FaultList)


class BadFault(ValueError):
    pass


def make_fault(
    kind: str,
    target: str = "",
    duration: float | None = None,
    *,
    delay: float = 0.0,
    jitter: float = 0.0,
    loss: float = 0.0,
    link: str = "cmd",
    source: str = "cli",
    t: float | None = None,
) -> Fault:
    """A validated fault event (raises :class:`BadFault` with one line on anything wrong)."""
    if kind not in KINDS:
        raise BadFault(f"unknown fault kind {kind!r} (one of {', '.join(KINDS)})")
    if kind in GLOBAL_KINDS:
        if target:
            raise BadFault(f"{kind} applies to the whole arena, it takes no vehicle id")
    elif not target:
        raise BadFault(f"{kind} needs a vehicle id")
    if duration is not None and not (duration > 0.0):
        raise BadFault(f"duration must be > 0 s, got {duration}")
    if kind == "latency" and not (delay > 0.0 or jitter > 0.0):
        raise BadFault("latency needs --ms (and optionally --jitter-ms) > 0")
    if kind == "loss" and not (0.0 < loss <= 1.0):
        raise BadFault("loss needs a probability in (0, 1]")
    try:
        return msgspec.convert(
            dict(
                id=uuid.uuid4().hex[:12],
                kind=kind,
                target=target,
                duration=math.inf if duration is None else float(duration),
                delay=delay,
                jitter=jitter,
                loss=loss,
                link=link,
                source=source,
                t=time.time() if t is None else t,
            ),
            Fault,
        )
    except msgspec.ValidationError as exc:
        raise BadFault(str(exc)) from None


def make_clear(kind: str = "", target: str = "", fault_id: str = "", source: str = "cli") -> Clear:
    if kind and kind not in KINDS:
        raise BadFault(f"unknown fault kind {kind!r}")
    return Clear(id=fault_id, kind=kind, target=target, source=source, t=time.time())


def encode(ev: msgspec.Struct) -> bytes:
    return _enc.encode(ev)


def decode_event(payload: bytes) -> Event:
    try:
        return _dec_event.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise BadFault(str(exc)) from None


def decode_list(payload: bytes) -> FaultList:
    try:
        return _dec_list.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise BadFault(str(exc)) from None


@dataclass
class FaultTable:
    """The active faults, by id; expiry by the wall clock."""

    faults: dict[str, Fault] = field(default_factory=dict)
    cleared: set[str] = field(default_factory=set)
    version: int = 0

    def apply(self, ev: Event) -> None:
        if isinstance(ev, Fault):
            if ev.id not in self.cleared and ev.id not in self.faults:
                self.faults[ev.id] = ev
                self.version += 1
            return
        drop = [
            f.id
            for f in self.faults.values()
            if (not ev.id or f.id == ev.id)
            and (not ev.kind or f.kind == ev.kind)
            and (not ev.target or f.target == ev.target)
        ]
        if ev.id:
            self.cleared.add(ev.id)
        for fid in drop:
            self.faults.pop(fid)
            self.cleared.add(fid)
        if drop:
            self.version += 1

    def expire(self, now: float | None = None) -> bool:
        now = time.time() if now is None else now
        gone = [f.id for f in self.faults.values() if now >= f.t + f.duration]
        for fid in gone:
            self.faults.pop(fid)
            self.cleared.add(fid)
        if gone:
            self.version += 1
        return bool(gone)

    def active(self, kind: str | None = None, target: str | None = None) -> list[Fault]:
        return [
            f
            for f in self.faults.values()
            if (kind is None or f.kind == kind) and (target is None or f.target in ("", target))
        ]

    def any(self, kind: str, target: str | None = None) -> bool:
        return bool(self.active(kind, target))

    def link_state(self, target: str, channel: str) -> dict:
        """What the faults say about one link ("cmd" or "data") of one vehicle."""
        down = self.any("cmd-cut" if channel == "cmd" else "data-cut", target)
        delay = jitter = loss = 0.0
        for f in self.active("latency", target):
            if f.link in (channel, "both"):
                delay = max(delay, f.delay)
                jitter = max(jitter, f.jitter)
        for f in self.active("loss", target):
            if f.link in (channel, "both"):
                loss = max(loss, f.loss)
        return dict(down=down, delay=delay, jitter=jitter, loss=loss)


def event_key(arena: str, ev: Event) -> str:
    target = ev.target or keys.FAULT_ALL
    return keys.fault(arena, ev.kind if isinstance(ev, Fault) else "clear", target)


def events_key(arena: str) -> str:
    return keys.fault(arena, keys.WILD, keys.WILD)


def list_key(arena: str) -> str:
    return keys.faults(arena)


class FaultBoard:
    """A service's view of the faults: subscribes to events, polls from its own loop.

    ``serve=True`` also answers the listing queryable (drained in :meth:`poll`, never in a Zenoh
    callback). On start it asks any other board for the current list (late joiner).
    """

    def __init__(self, session, arena: str, serve: bool = False, fetch: bool = True):
        import zenoh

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
    import zenoh

    from channels import session as zs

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
