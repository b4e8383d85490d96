"""One fault-injection API and one fault vocabulary for the whole arena: the CLI (`arena inject`),
campaigns, the dashboard and the lockstep simulator.

A fault is a typed, versioned event published on ``arena/<arena>/fault/<kind>/<target>``; it holds
for ``duration`` seconds from when it takes effect, or until an explicit clear. Every service keeps
a :class:`FaultTable` of the active faults and derives its own state from it (level-based, so a
late or repeated event is harmless). A service believes an event only when its key and payload
agree, its target is alive and its times are sane, and not beyond a rate (:class:`Receiver`):

=============  ===========  =====================================================================
kind           target       effect (who applies it)
=============  ===========  =====================================================================
mocap_outage   (all)        no frame for any vehicle (mocap service: MOCAP_STATE.outage)
mocap_crash    (all)        the mocap service publishes nothing at all
occlusion      vehicle id   no frame for that vehicle (mocap service: MOCAP_STATE.visible)
command_loss   vehicle id   command link down (the ground station's command publisher, LINK.down)
data_loss      vehicle id   data link down both ways: updates (ground) and telemetry (vehicle)
latency        vehicle id   LINK.delay / jitter on its cmd (or data, or both) link
loss           vehicle id   LINK.loss on its cmd (or data, or both) link
kill           vehicle id   power cut (vehicle process): it falls, no telemetry, no token;
                            cleared or expired, it powers on again on the floor below
=============  ===========  =====================================================================

The names are the same in campaign files, the simulator, the wire and the dashboard; the command
line spells them with dashes (``mocap-outage``, ``command-loss``): :func:`cli_name` and
:func:`from_cli` are the one mapping. The simulator models four of them (:data:`SIM_KINDS`).

How the events travel over Zenoh is :mod:`channels.fault_board`.
"""

from __future__ import annotations

import collections
import heapq
import math
import time
import uuid
from collections.abc import Callable
from typing import Annotated, Literal

import msgspec

from channels import keys
from channels.messages import Id

FAULT_SCHEMA = 2

KINDS = (
    "mocap_outage",
    "mocap_crash",
    "occlusion",
    "command_loss",
    "data_loss",
    "latency",
    "loss",
    "kill",
)
GLOBAL_KINDS = frozenset({"mocap_outage", "mocap_crash"})
SIM_KINDS = ("mocap_outage", "occlusion", "command_loss", "data_loss")
"""The kinds a campaign file can give and the simulator models."""
MOCAP_KINDS = frozenset({"mocap_outage", "occlusion"})
"""Kinds that stop the frames of a vehicle (and with them its state updates)."""


def cli_name(kind: str) -> str:
    """How the command line spells a kind: ``command_loss`` -> ``command-loss``."""
    return kind.replace("_", "-")


def from_cli(name: str) -> str:
    """A kind from its command-line spelling: ``command-loss`` -> ``command_loss``."""
    return name.replace("-", "_")


SOURCES = ("cli", "dashboard", "campaign", "test")

Kind = Literal[KINDS]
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
    if duration is not None and not (duration <= MAX_DURATION or math.isinf(duration)):
        raise BadFault(f"duration must be at most {MAX_DURATION:g} s, got {duration:g}")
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


MAX_ACTIVE = 256  # faults in force at once in one table; more are refused
MAX_DURATION = 24 * 3600.0  # s; longer than this is "until cleared" (duration inf) or nothing
CLOCK_SKEW = 5.0  # s: an event's time of issue must be this near the receiver's clock
RATE, BURST = 50.0, 100  # fault events a receiver believes per second, sustained and at once
REMEMBERED = 4096  # ids of ended faults kept, so a late copy does not bring one back


class FaultTable:
    """The active faults, by id and by (kind, target), with their ends in a heap.

    A fault holds from its ``t`` for ``duration``; a receiver stamps ``t`` with its own clock when
    the event arrives (:class:`Receiver`), so ``--for S`` counts from when the fault takes effect.
    Lookups and an expiry with nothing due cost O(1): mocap asks once per vehicle per change.
    """

    def __init__(self) -> None:
        self.faults: dict[str, Fault] = {}
        self.by_kind: dict[tuple[str, str], dict[str, Fault]] = {}
        self._ends: list[tuple[float, str]] = []  # (end, id), a heap
        self.ended: collections.OrderedDict[str, None] = collections.OrderedDict()
        self.version = 0
        self.full = 0  # faults refused: MAX_ACTIVE in force

    def apply(self, ev: Event) -> None:
        if isinstance(ev, Fault):
            if ev.id in self.ended or ev.id in self.faults:
                return
            if len(self.faults) >= MAX_ACTIVE:
                self.full += 1
                return
            self.faults[ev.id] = ev
            self.by_kind.setdefault((ev.kind, ev.target), {})[ev.id] = ev
            if not math.isinf(ev.duration):
                heapq.heappush(self._ends, (ev.t + ev.duration, ev.id))
            self.version += 1
            return
        if ev.id:
            drop = [ev.id] if ev.id in self.faults else []
            self._forget(ev.id)
        else:
            drop = [
                f.id
                for f in self.faults.values()
                if (not ev.kind or f.kind == ev.kind) and (not ev.target or f.target == ev.target)
            ]
        for fid in drop:
            self._remove(fid)
        if drop:
            self.version += 1

    def _forget(self, fid: str) -> None:
        self.ended[fid] = None
        while len(self.ended) > REMEMBERED:
            self.ended.popitem(last=False)

    def _remove(self, fid: str) -> None:
        f = self.faults.pop(fid, None)
        if f is not None:
            group = self.by_kind[(f.kind, f.target)]
            del group[fid]
            if not group:
                del self.by_kind[(f.kind, f.target)]
        self._forget(fid)

    def expire(self, now: float | None = None) -> bool:
        now = time.time() if now is None else now
        gone = False
        while self._ends and self._ends[0][0] <= now:
            _, fid = heapq.heappop(self._ends)
            if fid in self.faults:
                self._remove(fid)
                gone = True
        if gone:
            self.version += 1
        return gone

    def active(self, kind: str | None = None, target: str | None = None) -> list[Fault]:
        if kind is None:
            return [f for f in self.faults.values() if target is None or f.target in ("", target)]
        if target is None:
            return [f for (k, _), g in self.by_kind.items() if k == kind for f in g.values()]
        out = list(self.by_kind.get((kind, ""), {}).values())
        if target:
            out += self.by_kind.get((kind, target), {}).values()
        return out

    def any(self, kind: str, target: str | None = None) -> bool:
        if target is None:
            return any(k == kind for k, _ in self.by_kind)
        return (kind, "") in self.by_kind or (kind, target) in self.by_kind

    def link_state(self, target: str, channel: str) -> dict:
        """What the faults say about one link ("cmd" or "data") of one vehicle."""
        down = self.any("command_loss" if channel == "cmd" else "data_loss", target)
        delay = jitter = loss = 0.0
        for f in self.active("latency", target):
            if f.link in (channel, "both"):
                delay = max(delay, f.delay)
                jitter = max(jitter, f.jitter)
        for f in self.active("loss", target):
            if f.link in (channel, "both"):
                loss = max(loss, f.loss)
        return dict(down=down, delay=delay, jitter=jitter, loss=loss)


def check_fault(f: Fault, now: float, live: Callable[[str], bool], issued: bool = True) -> None:
    """Raise :class:`BadFault` unless ``f`` is to be believed at ``now``: a fleet-wide kind has
    no target, any other kind targets a live vehicle, and its times are finite and bounded.
    ``issued``: ``t`` is its time of issue (near now); else it is the time it took effect at
    another board (a late joiner's list): then not in the future and not over."""
    if f.kind in GLOBAL_KINDS:
        if f.target:
            raise BadFault(f"{f.kind} is fleet-wide, it takes no target ({f.target!r} given)")
    elif not f.target:
        raise BadFault(f"{f.kind} needs a vehicle as its target")
    elif not live(f.target):
        raise BadFault(f"no vehicle {f.target!r} is alive")
    if not math.isfinite(f.t):
        raise BadFault(f"time {f.t!r} is not finite")
    if not (math.isinf(f.duration) or f.duration <= MAX_DURATION):
        raise BadFault(f"duration {f.duration:g} s is over {MAX_DURATION:g} s")
    if f.t > now + CLOCK_SKEW or (issued and f.t < now - CLOCK_SKEW):
        raise BadFault(f"issued at {f.t:.3f}, {f.t - now:+.1f} s from this clock")
    if not issued and f.t + f.duration <= now:
        raise BadFault("already over")


class Receiver:
    """What a service does with a fault event it hears: believe it only when the key and the
    payload agree, :func:`check_fault` passes, and the arena is not flooding it (a token bucket of
    RATE events/s, BURST at once). A believed fault takes effect now: its ``t`` is the receiver's
    clock. Refusals are counted by reason (``refused``); ``log`` gets the first of each reason."""

    def __init__(self, arena: str, log: Callable[[str], None] | None = None):
        self.arena = arena
        self.log = log
        self.refused: collections.Counter[str] = collections.Counter()
        self._tokens = float(BURST)
        self._t_fill = time.monotonic()

    def accept(self, key: object, payload: bytes, now: float, live: Callable[[str], bool]):
        """The event to apply, or None (refused, counted)."""
        mono = time.monotonic()
        self._tokens = min(BURST, self._tokens + (mono - self._t_fill) * RATE)
        self._t_fill = mono
        if self._tokens < 1.0:
            return self._refuse("flood", "over the rate limit")
        self._tokens -= 1.0
        try:
            ev = decode_event(payload)
            kind, target = keys.parse_fault(key, self.arena)
            said = ev.kind if isinstance(ev, Fault) else "clear"
            if kind != said or target != (ev.target or keys.FAULT_ALL):
                raise BadFault(f"key {str(key)!r} does not say {said} {ev.target or 'all'}")
            if isinstance(ev, Clear):
                if ev.kind and ev.kind not in KINDS:
                    raise BadFault(f"unknown fault kind {ev.kind!r}")
                return ev
            check_fault(ev, now, live)
        except BadFault as exc:
            return self._refuse("bad", str(exc))
        except ValueError as exc:  # keys.parse_fault
            return self._refuse("bad", str(exc))
        return msgspec.structs.replace(ev, t=now)

    @property
    def rejected(self) -> int:
        return sum(self.refused.values())

    def _refuse(self, reason: str, detail: str) -> None:
        self.refused[reason] += 1
        if self.log is not None and self.refused[reason] == 1:
            self.log(f"refusing fault events ({detail}); counting them")
        return None


def event_key(arena: str, ev: Event) -> str:
    target = ev.target or keys.FAULT_ALL
    return keys.fault(arena, ev.kind if isinstance(ev, Fault) else "clear", target)


def events_key(arena: str) -> str:
    return keys.fault(arena, keys.WILD, keys.WILD)


def list_key(arena: str) -> str:
    return keys.faults(arena)
