"""The flight recorder's file: MCAP, one format for the live arena and the simulator.

Channels are named after the key expressions (``arena/<arena>/vehicle/<id>/telemetry``,
``…/cmd``, ``…/update``, ``arena/<arena>/batch/<source>/truth``, the mocap batch, the faults,
``…/liveliness``), messages are JSON (``message_encoding = "json"``) and each channel's schema is
the JSON Schema msgspec generates from the very Struct the wire decodes into (channels.messages):
one source of truth for the wire and the log. A float that is not finite (an age of inf before
the first command, a latency of NaN) is written as the string "NaN", "Infinity" or "-Infinity",
which the schemas allow, so every message decodes back to the same Struct and the file stays
strict JSON. Each vehicle also gets ``arena/<arena>/vehicle/<id>/pose`` in Foxglove's well-known
``foxglove.PoseInFrame`` schema (frame ``world``), so a recording opens as a 3D scene.

Chunks are zstd-compressed and closed at least every ``flush_every`` s, so a recorder killed
without warning leaves a file whose chunks up to that second can be read (:func:`read` with
``tolerant``); :meth:`FlightLog.close` writes the summary and the index.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import msgspec
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from channels import faults
from channels import messages as msg

LIBRARY = "zenoh-arena"
SCHEMA_PREFIX = "zenoh_arena."
NON_FINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


class Liveliness(msgspec.Struct, frozen=True, tag="liveliness"):
    """A liveliness token appeared or went: ``key`` is its key (alive/<role>/<id>)."""

    key: str
    alive: bool


class Estimate(msgspec.Struct, frozen=True, tag="estimate"):
    """The onboard estimate of a simulated trial (world-frame position and velocity, Euler
    angles) and the phase it flew in, at the recording rate."""

    t: float
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    phi: float
    theta: float
    psi: float
    phase: str


class Trial(msgspec.Struct, frozen=True, tag="trial"):
    """A campaign trial's place in the recording: its row of trials.csv, its topic prefix and,
    for a live campaign (whose trials share one arena), its vehicle and the log-time span of its
    flight."""

    index: int
    case: str
    trial: int
    seed: int
    variant: str
    profile: str
    prefix: str  # every channel of the trial starts with it (an arena name of its own)
    vehicle: str = ""  # live: the vehicle that flew it
    start_ns: int = 0  # live: its flight's log-time span (0, 0: the prefix's whole recording)
    end_ns: int = 0


STRUCTS: dict[str, type] = {
    k.__name__: k
    for k in (
        msg.Command, msg.StateUpdate, msg.MocapPose, msg.Truth, msg.TruthBatch, msg.MocapBatch,
        msg.CommandBatch, msg.UpdateBatch, msg.Telemetry, msg.Transition, faults.Fault,
        faults.Clear, Liveliness, Estimate, Trial,
    )
}  # fmt: skip
"""Every Struct a recording holds, by its schema name (without SCHEMA_PREFIX)."""

POSE_SCHEMA_NAME = "foxglove.PoseInFrame"
_VEC = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
POSE_SCHEMA: dict[str, Any] = {
    "title": POSE_SCHEMA_NAME,
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC, "orientation": _QUAT}},
    },
}
"""Foxglove's JSON Schema of PoseInFrame (foxglove-sdk schemas/jsonschema/PoseInFrame.json)."""


class FlightLogError(ValueError):
    """A file that is not a readable recording: one line naming it and what is wrong."""


def _allow_non_finite(node: Any) -> Any:
    """msgspec's schema with every number also allowed as "NaN" / "Infinity" / "-Infinity"."""
    if isinstance(node, dict):
        if node.get("type") == "number":
            rest = {k: v for k, v in node.items() if k != "type"}
            return {"anyOf": [{"type": "number", **rest}, {"enum": list(NON_FINITE)}]}
        return {k: _allow_non_finite(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_allow_non_finite(v) for v in node]
    return node


def json_schema(kind: type) -> dict[str, Any]:
    """The JSON Schema of ``kind``'s messages as recorded."""
    return _allow_non_finite(msgspec.json.schema(kind))


def _finite_only(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return _name(x)
    if isinstance(x, dict):
        return {k: _finite_only(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_only(v) for v in x]
    return x


_FLOAT_FIELDS: dict[type, tuple[str, ...]] = {}


def _float_fields(kind: type) -> tuple[str, ...]:
    names = _FLOAT_FIELDS.get(kind)
    if names is None:
        names = _FLOAT_FIELDS[kind] = tuple(
            f.name for f in msgspec.structs.fields(kind) if f.type is float
        )
    return names


def _name(x: float) -> str:
    return "NaN" if math.isnan(x) else ("Infinity" if x > 0 else "-Infinity")


_JSON = msgspec.json.Encoder()


def encode(m: msgspec.Struct) -> bytes:
    """One message as recorded: msgspec's JSON, non-finite floats as strings."""
    data = _JSON.encode(m)
    if b"null" not in data:  # the common case: every float finite (msgspec writes NaN as null)
        return data
    # the usual non-finite ones are top-level (an age of inf, a latency of NaN): patch those
    d = msgspec.to_builtins(m)
    for name in _float_fields(type(m)):
        v = getattr(m, name)
        if not math.isfinite(v):
            d[name] = _name(v)
    out = msgspec.json.encode(d)
    if b"null" not in out:
        return out
    return msgspec.json.encode(_finite_only(d))  # deeper down (a batch row, a transition)


def _restore(x: Any) -> Any:
    if isinstance(x, str) and x in NON_FINITE:
        return NON_FINITE[x]
    if isinstance(x, dict):
        return {k: _restore(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_restore(v) for v in x]
    return x


def decode(schema_name: str, data: bytes) -> Any:
    """A recorded message back as its Struct (the pose channel: a plain dict)."""
    if schema_name == POSE_SCHEMA_NAME:
        return msgspec.json.decode(data)
    kind = STRUCTS.get(schema_name.removeprefix(SCHEMA_PREFIX))
    if kind is None:
        raise FlightLogError(f"unknown schema {schema_name!r}")
    try:
        return msgspec.json.decode(data, type=kind)
    except msgspec.ValidationError:  # a non-finite float, written as a string
        return msgspec.convert(_restore(msgspec.json.decode(data)), kind)


def pose(t_ns: int, x, y, z, qw, qx, qy, qz) -> dict[str, Any]:
    """A foxglove.PoseInFrame message in the world frame (z up, as the arena's)."""
    return {
        "timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
        "frame_id": "world",
        "pose": {
            "position": {"x": float(x), "y": float(y), "z": float(z)},
            "orientation": {"x": float(qx), "y": float(qy), "z": float(qz), "w": float(qw)},
        },
    }


class FlightLog:
    """An MCAP file being written; channels are registered on first use."""

    def __init__(self, path, flush_every: float = 1.0, chunk_size: int = 4 * 1024 * 1024):
        self.path = str(path)
        self.file = open(self.path, "wb")  # noqa: SIM115 (closed by close())
        self.writer = Writer(self.file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library=LIBRARY)
        self.flush_every = flush_every
        self.t_flush = time.monotonic()
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.bytes = 0
        self.closed = False

    def _schema(self, name: str, schema: dict) -> int:
        sid = self.schemas.get(name)
        if sid is None:
            data = msgspec.json.encode(schema)
            sid = self.schemas[name] = self.writer.register_schema(name, "jsonschema", data)
        return sid

    def _channel(self, topic: str, schema_name: str, schema: dict) -> int:
        cid = self.channels.get(topic)
        if cid is None:
            sid = self._schema(schema_name, schema)
            cid = self.channels[topic] = self.writer.register_channel(topic, "json", sid)
        return cid

    def write(self, topic: str, m: msgspec.Struct, log_ns: int, publish_ns: int | None = None):
        """Record one Struct on ``topic`` at log time ``log_ns`` (ns)."""
        kind = type(m)
        cid = self.channels.get(topic)
        if cid is None:
            cid = self._channel(topic, SCHEMA_PREFIX + kind.__name__, json_schema(kind))
        self._add(topic, cid, encode(m), log_ns, publish_ns)

    def write_raw(self, topic: str, schema_name: str, data: bytes, log_ns: int) -> None:
        """Record an already encoded message (copied from another recording)."""
        cid = self.channels.get(topic)
        if cid is None:
            if schema_name == POSE_SCHEMA_NAME:
                schema = POSE_SCHEMA
            else:
                kind = STRUCTS.get(schema_name.removeprefix(SCHEMA_PREFIX))
                if kind is None:
                    raise FlightLogError(f"unknown schema {schema_name!r}")
                schema = json_schema(kind)
            cid = self._channel(topic, schema_name, schema)
        self._add(topic, cid, data, log_ns, None)

    def write_pose(self, topic: str, t_ns: int, x, y, z, qw, qx, qy, qz) -> None:
        """Record a foxglove.PoseInFrame on ``topic``."""
        cid = self.channels.get(topic)
        if cid is None:
            cid = self._channel(topic, POSE_SCHEMA_NAME, POSE_SCHEMA)
        data = msgspec.json.encode(pose(t_ns, x, y, z, qw, qx, qy, qz))
        self._add(topic, cid, data, t_ns, None)

    def _add(self, topic: str, cid: int, data: bytes, log_ns: int, publish_ns: int | None):
        log_ns = max(int(log_ns), 0)
        pub = log_ns if publish_ns is None else max(int(publish_ns), 0)
        self.writer.add_message(cid, log_time=log_ns, data=data, publish_time=pub)
        self.bytes += len(data)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.add_metadata(name, data)

    def tick(self, force: bool = False) -> None:
        """Close the open chunk if ``flush_every`` s have passed (or ``force``)."""
        now = time.monotonic()
        if force or now - self.t_flush >= self.flush_every:
            self.writer.flush()
            self.t_flush = now

    def close(self) -> None:
        """Write the summary and the index; the file is complete."""
        if self.closed:
            return
        self.closed = True
        self.writer.finish()
        self.file.close()


def read(path, tolerant: bool = False) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, schema name, log time ns, data) of every message, in file order.

    ``tolerant``: a file cut short (its writer killed) is read up to its last whole record;
    otherwise a file that is not a complete MCAP recording raises :class:`FlightLogError`."""
    try:
        f = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise FlightLogError(f"{path}: cannot read: {exc.strerror or exc}") from None
    with f:
        try:
            if tolerant:
                yield from _stream(f)
                return
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise FlightLogError(f"{path}: not a complete MCAP recording (no summary)")
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                name = schema.name if schema is not None else ""
                yield channel.topic, name, message.log_time, message.data
        except FlightLogError:
            raise
        except (McapError, ValueError, EOFError, OSError, KeyError, IndexError) as exc:
            raise FlightLogError(f"{path}: not a readable MCAP recording ({exc})") from None


def _stream(f) -> Iterator[tuple[str, str, int, bytes]]:
    from mcap.records import Channel, Message, Schema

    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, int]] = {}
    try:
        for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, rec.schema_id)
            elif isinstance(rec, Message):
                topic, sid = channels[rec.channel_id]
                yield topic, schemas.get(sid, ""), rec.log_time, rec.data
    except (McapError, ValueError, EOFError, KeyError) as exc:
        if "magic" in str(exc).lower() and not channels:
            raise FlightLogError(f"{getattr(f, 'name', '?')}: not an MCAP file ({exc})") from None
        return  # the cut: everything before it has been read
