"""Typed, versioned messages: the payloads of every arrow in the arena loop.

The lockstep simulator moves the same fields in arrays; the Zenoh transport carries these Structs
msgpack-encoded. Every Struct carries ``schema`` so a peer built from another version is refused
rather than misread (docs/architecture.md, principle 5). Decoding validates types and ranges;
values that msgspec cannot bound (NaN, inf) are refused by :func:`finite` before anything is
applied.
"""

from __future__ import annotations

import hashlib
import math
import operator
from collections.abc import Callable
from typing import Annotated, Literal, get_args, get_origin

import msgspec

from vehicle import limits

SCHEMA = 2
"""Bump when a field changes meaning; decoders refuse any other value."""

Seq = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
LeaseToken = Annotated[int, msgspec.Meta(ge=0, le=2**62)]
"""The secret of an owner's lease on a vehicle (0: none)."""
Id = Annotated[str, msgspec.Meta(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-]+$")]
Schema = Annotated[int, msgspec.Meta(ge=SCHEMA, le=SCHEMA)]

# The firmware's own input bounds (vehicle.limits), declared as the message ranges too
MAX_THRUST = limits.MAX_THRUST
MAX_RATE = limits.MAX_RATE
MAX_SPEED = limits.MAX_SPEED
MAX_ANGLE = limits.MAX_ANGLE
MAX_POSITION = limits.MAX_POSITION

Thrust = Annotated[float, msgspec.Meta(ge=0.0, le=MAX_THRUST)]
Rate = Annotated[float, msgspec.Meta(ge=-MAX_RATE, le=MAX_RATE)]
Speed = Annotated[float, msgspec.Meta(ge=-MAX_SPEED, le=MAX_SPEED)]
Angle = Annotated[float, msgspec.Meta(ge=-MAX_ANGLE, le=MAX_ANGLE)]
Position = Annotated[float, msgspec.Meta(ge=-MAX_POSITION, le=MAX_POSITION)]


class Command(msgspec.Struct, frozen=True, tag="cmd"):
    """Command channel, offboard -> vehicle, ~60 Hz (Section II-C): desired c and body rates.

    ``mocap_ok`` is the explicit flag of Section IV-C: False means the ground station has stopped
    receiving motion-capture data for this vehicle, so the firmware must take over.
    """

    seq: Seq
    c: Thrust
    p: Rate
    q: Rate
    r: Rate
    mocap_ok: bool
    sent_ns: int = 0  # sender's clock, for latency measurement only; never used for control
    lease: LeaseToken = 0  # the owner's lease: a vehicle obeys only its current owner
    schema: Schema = SCHEMA


LEASE_TIMEOUT = 1.0  # s without a command from its owner: a vehicle's lease is free again


class Lease(msgspec.Struct, frozen=True, tag="lease"):
    """Ground station -> vehicle: take (or keep) ownership of the vehicle.

    The vehicle grants it when it has no owner, when its owner's liveliness token has gone or its
    owner has not commanded it for LEASE_TIMEOUT s, or when ``take_over`` says so; from then on it
    accepts only commands and updates that carry ``token`` (each lease counts its own sequence
    numbers), and its telemetry names the owner, the lease's epoch and its tag. Only ground
    stations may put leases and only the vehicle may read them (channels.access), so the token
    stays between the two."""

    owner: Id  # the ground station's id: its liveliness token is alive/offboard/<owner>
    token: Annotated[int, msgspec.Meta(ge=1, le=2**62)]
    take_over: bool = False
    schema: Schema = SCHEMA


def lease_tag(token: int) -> int:
    """A fingerprint of a lease token, shown in telemetry: it tells an owner that the lease is its
    own (not an earlier process's under the same id) and gives nobody the token."""
    return int.from_bytes(hashlib.sha256(token.to_bytes(8, "big")).digest()[:4], "big")


class StateUpdate(msgspec.Struct, frozen=True, tag="update"):
    """Data channel, offboard -> vehicle, 10 Hz: the offboard estimate N steps old (eqs 21-22).

    Velocities are in the yawed frame Y of eq (12); angles are the Euler angles of eqs (8)-(10).
    """

    seq: Seq
    x: Position
    y: Position
    z: Position
    vx: Speed
    vy: Speed
    vz: Speed
    phi: Angle
    theta: Angle
    psi: Angle
    stationary: bool = False  # mocap sees a stationary hover: the vehicle may calibrate (Sec. V-B)
    lease: LeaseToken = 0  # the owner's lease (see Command)
    schema: Schema = SCHEMA


class MocapPose(msgspec.Struct, frozen=True, tag="pose"):
    """Motion capture, 200 Hz: position (m) and attitude quaternion (w, x, y, z) of one vehicle."""

    seq: Seq
    t: float  # capture time (when the measured pose was true), the mocap service's clock, s
    x: Position
    y: Position
    z: Position
    qw: float
    qx: float
    qy: float
    qz: float
    schema: Schema = SCHEMA


class Truth(msgspec.Struct, frozen=True, tag="truth"):
    """Simulation only: the plant's true pose, vehicle -> mocap service."""

    seq: Seq
    t: float
    x: Position
    y: Position
    z: Position
    qw: float
    qx: float
    qy: float
    qz: float
    vx: Speed = 0.0
    vy: Speed = 0.0
    vz: Speed = 0.0
    schema: Schema = SCHEMA


TruthRow = tuple[Position, Position, Position, float, float, float, float, Speed, Speed, Speed]
"""(x, y, z, qw, qx, qy, qz, vx, vy, vz): the fields of one :class:`Truth`."""

PoseRow = tuple[Position, Position, Position, float, float, float, float]
"""(x, y, z, qw, qx, qy, qz): the fields of one :class:`MocapPose`."""


class TruthBatch(msgspec.Struct, frozen=True, tag="truth-batch"):
    """Simulation only: the true poses of every vehicle a process hosts, one message per 200 Hz
    tick (one Zenoh put instead of K). ``rows[i]`` belongs to ``ids[i]``.

    ``t`` is when the rows were true, on the publishing process's own clock (any origin, it must
    only run forward at real-time rate): the mocap service maps it onto its own clock to stamp
    the poses it measures from these rows (mocap.service.ClockMap)."""

    seq: Seq  # per publishing process
    t: float  # when the rows were true, the process's own clock, s
    ids: list[Id]
    rows: list[TruthRow]
    schema: Schema = SCHEMA


class MocapBatch(msgspec.Struct, frozen=True, tag="pose-batch"):
    """Motion capture, 200 Hz: one frame of every visible vehicle in one message (one put per
    frame instead of one per vehicle). ``seqs[i]``, ``rows[i]`` and ``ts[i]`` belong to
    ``ids[i]``, with the meaning of :class:`MocapPose`'s ``seq``, fields and ``t``.

    ``ts[i]`` is the capture time of ``rows[i]`` (when the pose it measures was true), which is
    what an estimator must use: vehicles in different processes are captured at different times,
    and none exactly at the frame time ``t``. ``ts`` is empty from a sender older than the field
    (then ``t`` is the capture time of every row); it was added with a default, so old and new
    peers still decode each other (the schema is unchanged)."""

    t: float  # frame time, when the service made this frame, its own clock, s
    ids: list[Id]
    seqs: list[Seq]
    rows: list[PoseRow]
    schema: Schema = SCHEMA
    ts: list[float] = []  # capture time of each row, the mocap service's clock, s


def capture_times(batch: MocapBatch) -> list[float]:
    """The capture time of every row of ``batch`` (``ts``, or ``t`` for each row if empty)."""
    return batch.ts if batch.ts else [batch.t] * len(batch.ids)


CommandRow = tuple[Seq, Thrust, Rate, Rate, Rate, bool]
"""(seq, c, p, q, r, mocap_ok): the fields of one :class:`Command`."""

UpdateRow = tuple[Seq, Position, Position, Position, Speed, Speed, Speed, Angle, Angle, Angle, bool]
"""(seq, x, y, z, vx, vy, vz, phi, theta, psi, stationary): the fields of one
:class:`StateUpdate`."""


class CommandBatch(msgspec.Struct, frozen=True, tag="cmd-batch"):
    """One ground-station pass's commands to the vehicles of one vehicle process, in one message
    (one put instead of one per vehicle; the per-vehicle ``cmd`` keys stay, for other clients).
    ``rows[i]`` is the command to ``ids[i]``; ``sent_ns`` and ``lease`` mean what they mean in
    :class:`Command`, for every row."""

    seq: Seq  # per publisher and key
    ids: list[Id]
    rows: list[CommandRow]
    sent_ns: int = 0
    lease: LeaseToken = 0
    schema: Schema = SCHEMA


class UpdateBatch(msgspec.Struct, frozen=True, tag="update-batch"):
    """State updates to the vehicles of one vehicle process, in one message; ``rows[i]`` is the
    update to ``ids[i]`` (:class:`StateUpdate`'s fields), every row under ``lease``."""

    seq: Seq  # per publisher and key
    ids: list[Id]
    rows: list[UpdateRow]
    lease: LeaseToken = 0
    schema: Schema = SCHEMA


class Transition(msgspec.Struct, frozen=True):
    """One supervisor transition of Fig. 4: when, from which phase, to which, and why."""

    t: float
    src: str
    dst: str
    reason: str


class Telemetry(msgspec.Struct, frozen=True, tag="telemetry"):
    """Vehicle -> anyone, >= 30 Hz: what the firmware is doing and how healthy its links are."""

    seq: Seq
    id: Id
    t: float  # vehicle's own clock since start, s
    phase: str
    reason: str
    # onboard estimate (world frame position, yawed-frame velocity, Euler angles)
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    phi: float
    theta: float
    psi: float
    cmd_age: float  # s since the last accepted command; inf before the first
    update_age: float  # s since the last accepted state update; inf before the first
    mocap_ok: bool
    rejected_cmd: int
    rejected_update: int
    rejected_decode: int
    stale_cmd: int
    steps: int
    late_steps: int
    cmd_latency_ms: float = float("nan")  # last command's publish-to-use latency, if clocks agree
    transitions: list[Transition] = []  # most recent transitions, newest last
    schema: Schema = SCHEMA
    # last command's publish-to-accepted latency (the firmware latched it on arrival), ms; inf
    # while none has been accepted (as cmd_age)
    cmd_accept_ms: float = float("inf")
    owner: str = ""  # the ground station that owns the vehicle ("" none yet)
    lease_epoch: int = 0  # counts the leases granted since power-on
    lease_tag: int = 0  # lease_tag(token) of its lease: its owner knows the lease is its own
    foreign: int = 0  # commands and updates refused: not from the owner's lease
    firmware: str = "paper"  # the firmware profile it flies: paper, aided (vehicle.config)


class TelemetryBatch(msgspec.Struct, frozen=True, tag="telemetry-batch"):
    """The telemetry of every vehicle a process hosts, 30 Hz, in one message (one put instead of
    K). The per-vehicle ``telemetry`` keys carry the same messages while someone subscribes to
    them."""

    seq: Seq  # per publishing process
    rows: list[Telemetry]
    schema: Schema = SCHEMA


class ReplayState(msgspec.Struct, frozen=True, tag="replay-state"):
    """`arena replay` -> dashboards, 5 Hz: where the replay stands (recording seconds)."""

    source: str  # the recording's file name
    t: Annotated[float, msgspec.Meta(ge=0.0, le=1e9)]
    duration: Annotated[float, msgspec.Meta(ge=0.0, le=1e9)]
    rate: Annotated[float, msgspec.Meta(ge=0.01, le=100.0)]
    paused: bool
    schema: Schema = SCHEMA


class ReplayControl(msgspec.Struct, frozen=True, tag="replay-control"):
    """A dashboard -> `arena replay`: play, pause, seek to ``value`` s, or play at rate
    ``value``."""

    action: Literal["play", "pause", "seek", "rate"]
    value: Annotated[float, msgspec.Meta(ge=0.0, le=1e9)] = 0.0
    schema: Schema = SCHEMA


Message = (
    Command | Lease | StateUpdate | MocapPose | Truth | Telemetry | TruthBatch | MocapBatch
    | CommandBatch | UpdateBatch | TelemetryBatch
)  # fmt: skip


def finite(msg: msgspec.Struct) -> bool:
    """True when every float field is finite: msgspec's range checks pass NaN through."""
    if isinstance(msg, (TruthBatch, MocapBatch, CommandBatch, UpdateBatch)):
        return _batch_ok(msg)
    if isinstance(msg, TelemetryBatch):
        return all(map(finite, msg.rows))
    floats = _floats.get(type(msg))
    if floats is None:
        floats = _floats[type(msg)] = _float_getter(type(msg))
    try:  # one sum in C: a NaN or inf anywhere makes it non-finite
        return math.isfinite(sum(floats(msg)))
    except OverflowError:
        return False


def _float_getter(kind: type) -> Callable[[msgspec.Struct], tuple]:
    """The float fields of a Struct that must be finite (all but _MAY_BE_INF), as one getter."""
    names = [
        f.name
        for f in msgspec.structs.fields(kind)
        if (f.type is float or get_origin(f.type) is Annotated and get_args(f.type)[0] is float)
        and f.name not in _MAY_BE_INF
    ]
    get = operator.attrgetter(*names) if names else (lambda _: ())
    return (lambda m: (get(m),)) if len(names) == 1 else get


_floats: dict[type, Callable[[msgspec.Struct], tuple]] = {}


def _batch_ok(msg) -> bool:
    """A batch: as many rows (and seqs) as ids, and every number finite (a NaN or inf anywhere
    makes the sum non-finite: one pass in C, no per-row Python)."""
    n = len(msg.ids)
    if len(msg.rows) != n:
        return False
    ts: list[float] = []
    if isinstance(msg, MocapBatch):
        ts = msg.ts
        if len(msg.seqs) != n or len(ts) not in (0, n):
            return False
    t = getattr(msg, "t", 0.0)
    try:
        return math.isfinite(t + sum(ts)) and math.isfinite(sum(map(sum, msg.rows)))
    except OverflowError:
        return False


_MAY_BE_INF = frozenset({"cmd_age", "update_age", "cmd_latency_ms", "cmd_accept_ms"})

_decoders: dict[type, msgspec.msgpack.Decoder] = {}
_encoder = msgspec.msgpack.Encoder()


class RejectedMessage(ValueError):
    """Raised by :func:`decode` for any payload that must not be applied."""


def encode(msg: msgspec.Struct) -> bytes:
    return _encoder.encode(msg)


def decode(payload: bytes, kind: type[msgspec.Struct]):
    """Decode and validate one payload; raise :class:`RejectedMessage` on anything suspicious."""
    dec = _decoders.get(kind)
    if dec is None:
        dec = _decoders[kind] = msgspec.msgpack.Decoder(kind)
    try:
        msg = dec.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise RejectedMessage(str(exc)) from None
    if not finite(msg):
        raise RejectedMessage("non-finite value, or a batch whose lists differ in length")
    return msg
