"""One fault-injection API and one fault vocabulary for the whole arena: the CLI (`arena inject`),
campaigns, the dashboard and the lockstep simulator.

A fault is a typed, versioned event published on ``arena/<arena>/fault/<kind>/<target>``; it holds
for ``duration`` seconds (from its wall-clock time ``t``) or until an explicit clear. Every service
keeps a :class:`FaultTable` of the active faults and derives its own state from it (level-based, so
a late or repeated event is harmless):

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

import math
import time
import uuid
from dataclasses import dataclass, field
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


def event_key(arena: str, ev: Event) -> str:
    target = ev.target or keys.FAULT_ALL
    return keys.fault(arena, ev.kind if isinstance(ev, Fault) else "clear", target)


def events_key(arena: str) -> str:
    return keys.fault(arena, keys.WILD, keys.WILD)


def list_key(arena: str) -> str:
    return keys.faults(arena)
