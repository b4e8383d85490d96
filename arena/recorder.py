"""`arena record`: the flight recorder, a Zenoh client like any other (role recorder).

It subscribes to the vehicle processes' telemetry and truth batches, the ground station's command
and update batches, every vehicle's own command and update keys (any other client's), the mocap
service's batches, the fault events and the liveliness tokens, and writes them as they come into
one MCAP file (channels.flight_log), with a
``foxglove.PoseInFrame`` channel per vehicle drawn from its true pose at POSE_RATE (20 Hz; the
truth batches keep all 200 Hz).

- Zenoh's threads only queue the samples, in FIFO handlers (no Python callback, so no waiting
  for the interpreter lock on Zenoh's side); the main loop takes them, decodes and writes.
  Payloads that do not decode are counted as rejected, never written.
- Log time is the capture time the message carries (a vehicle's own clock, the mocap service's,
  a command's send time), mapped onto the wall clock by its offset at the first message of that
  clock (re-anchored if the clock restarts); a message without a stamp is logged at arrival.
  Publish time is the arrival.
- The per-vehicle telemetry, truth and mocap keys are not subscribed: the batches carry the
  same messages, and a subscriber there would make every vehicle process and the mocap service
  publish each vehicle on its own key as well. Each row of a telemetry batch is written on its
  vehicle's own telemetry channel (``arena/<arena>/vehicle/<id>/telemetry``), as if it had come
  on its key; command and update batches are written as they came, on their batch channels.
- Leases are never read (their tokens are the owners' secrets) and the lease fields of commands
  and updates are written as 0.
- Per channel it counts sequence gaps (a message the arena sent that the recorder did not get).
- Chunks close every second: a recorder killed outright leaves a file readable up to then;
  Ctrl-C or SIGTERM finishes the file (summary, index) and prints what it wrote.
"""

from __future__ import annotations

import collections
import sys
import time
from dataclasses import dataclass, field

import msgspec
import zenoh

from channels import faults, keys
from channels import flight_log as fl
from channels import messages as msg
from channels import session as zs
from channels.runtime import SignalStop, realtime, rt_priority, undeclare_quietly

POSE_RATE = 20.0  # Hz of the per-vehicle pose channel (the truth batches keep all 200)
QUEUE = 65536  # samples each subscription holds while the main loop writes (seconds of traffic)
REANCHOR = 1.0  # s: a stamp this far from its clock's mapping is a restarted clock


@dataclass
class Clock:
    """One sender's clock mapped onto the wall clock (ns)."""

    offset: int | None = None

    def log_ns(self, stamp_ns: int, arrival_ns: int) -> int:
        if self.offset is None or abs(stamp_ns + self.offset - arrival_ns) > REANCHOR * 1e9:
            self.offset = arrival_ns - stamp_ns
        return stamp_ns + self.offset


@dataclass
class Stats:
    """What the recorder saw per channel: messages written, sequence gaps, rejected payloads."""

    written: collections.Counter = field(default_factory=collections.Counter)
    gaps: collections.Counter = field(default_factory=collections.Counter)
    rejected: collections.Counter = field(default_factory=collections.Counter)
    last_seq: dict = field(default_factory=dict)

    def seq(self, topic: str, seq: int) -> None:
        last = self.last_seq.get(topic)
        if last is not None and seq > last + 1:
            self.gaps[topic] += seq - last - 1
        if last is None or seq > last:
            self.last_seq[topic] = seq


KINDS = {
    "telemetry": msg.Telemetry,
    "cmd": msg.Command,
    "update": msg.StateUpdate,
}
# plain typed decoders: a recording keeps a non-finite value as it came (flight_log writes it as
# a string), where channels.messages.decode would refuse the message before anything applies it
_DECODERS = {k: msgspec.msgpack.Decoder(t) for k, t in KINDS.items()}
_TRUTH = msgspec.msgpack.Decoder(msg.TruthBatch)
_MOCAP = msgspec.msgpack.Decoder(msg.MocapBatch)
_TELEMETRY = msgspec.msgpack.Decoder(msg.TelemetryBatch)
_BATCHES = {"cmd": msgspec.msgpack.Decoder(msg.CommandBatch),
            "update": msgspec.msgpack.Decoder(msg.UpdateBatch)}  # fmt: skip


class Recorder:
    def __init__(self, session, arena: str, path: str, vehicles: list[str] | None = None):
        self.session, self.arena = session, arena
        self.only = set(vehicles) if vehicles else None
        self.log = fl.FlightLog(path)
        self.stats = Stats()
        self.clocks: dict[tuple, Clock] = collections.defaultdict(Clock)
        self.t_pose: dict[str, int] = {}
        self._routes: dict[str, tuple[str | None, str]] = {}  # key -> what it carries
        self.t_start = time.monotonic()
        self.closing = False
        ids = sorted(self.only) if self.only else [keys.WILD]
        exprs = [keys.batch(arena, keys.WILD, leaf) for leaf in ("truth", "telemetry", "cmd")]
        exprs += [
            keys.batch(arena, keys.WILD, "update"),
            keys.batch(arena, keys.MOCAP_SOURCE, "mocap"),
        ]
        for vid in ids:
            exprs += [keys.cmd(arena, vid), keys.update(arena, vid)]
        exprs.append(keys.fault(arena, keys.WILD, keys.WILD))
        self.subs = [zs.queue_subscriber(session, e, QUEUE) for e in exprs]
        self.alive = zs.liveliness_subscriber(session, keys.alive(arena, keys.WILD, keys.WILD))

    def drain(self, liveliness: bool = True) -> int:
        """Write every queued sample and liveliness change; how many there were."""
        n = 0
        for sub in self.subs:
            arrival = time.time_ns()
            for _ in range(QUEUE):
                sample = sub.try_recv()
                if sample is None:
                    break
                self._write(str(sample.key_expr), sample.payload.to_bytes(), arrival)
                n += 1
        while liveliness and (s := self.alive.try_recv()) is not None:
            alive = s.kind == zenoh.SampleKind.PUT
            topic = f"{keys.arena_root(self.arena)}/liveliness"
            self.log.write(topic, fl.Liveliness(str(s.key_expr), alive), time.time_ns())
            self.stats.written[topic] += 1
            n += 1
        if not self.closing:
            self.log.tick()
        return n

    def _write(self, key: str, payload: bytes, arrival: int) -> None:
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = _route(key)
        kind, name = route
        try:
            if kind == "telemetry batch":
                self._telemetry(_TELEMETRY.decode(payload), arrival)
                return
            if kind == "cmd batch" or kind == "update batch":
                m = _BATCHES[kind.split()[0]].decode(payload)
                if self.only is not None:
                    keep = [i for i, v in enumerate(m.ids) if v in self.only]
                    ids, rows = [m.ids[i] for i in keep], [m.rows[i] for i in keep]
                    m = msgspec.structs.replace(m, ids=ids, rows=rows)
                self.stats.seq(key, m.seq)
                m = msgspec.structs.replace(m, lease=0)  # the owner's secret stays out
                sent = getattr(m, "sent_ns", 0)
                log_ns = sent if sent > 0 else arrival
                if not m.ids:
                    return
            elif kind == "cmd" or kind == "update":
                # the owner's secret stays out
                m = msgspec.structs.replace(_DECODERS[kind].decode(payload), lease=0)
                self.stats.seq(key, m.seq)
                log_ns = m.sent_ns if kind == "cmd" and m.sent_ns > 0 else arrival
            elif kind == "truth":
                m = _TRUTH.decode(payload)
                self.stats.seq(key, m.seq)
                log_ns = self.clocks["vehicles", name].log_ns(int(m.t * 1e9), arrival)
                self._poses(m, log_ns)
            elif kind == "mocap":
                m = _MOCAP.decode(payload)
                log_ns = self.clocks["mocap", ""].log_ns(int(m.t * 1e9), arrival)
                if self.only is not None:
                    keep = [i for i, v in enumerate(m.ids) if v in self.only]
                    m = msgspec.structs.replace(
                        m,
                        ids=[m.ids[i] for i in keep],
                        seqs=[m.seqs[i] for i in keep],
                        rows=[m.rows[i] for i in keep],
                        ts=[m.ts[i] for i in keep] if m.ts else [],
                    )
            elif kind == "fault":
                m = faults.decode_event(payload)
                log_ns = int(m.t * 1e9) if m.t > 0 else arrival
            else:
                self.stats.rejected[key] += 1
                return
        except (msg.RejectedMessage, msgspec.DecodeError, msgspec.ValidationError, KeyError):
            self.stats.rejected[key] += 1
            return
        self.log.write(key, m, log_ns, arrival)
        self.stats.written[key] += 1

    def _telemetry(self, b: msg.TelemetryBatch, arrival: int) -> None:
        """Each row on its vehicle's own telemetry channel."""
        root = keys.arena_root(self.arena)
        for m in b.rows:
            if self.only is not None and m.id not in self.only:
                continue
            topic = f"{root}/vehicle/{m.id}/telemetry"
            self.stats.seq(topic, m.seq)
            log_ns = self.clocks["vehicle", m.id].log_ns(int(m.t * 1e9), arrival)
            self.log.write(topic, m, log_ns, arrival)
            self.stats.written[topic] += 1

    def _poses(self, m: msg.TruthBatch, log_ns: int) -> None:
        every = int(1e9 / POSE_RATE)
        for vid, row in zip(m.ids, m.rows, strict=True):
            if self.only is not None and vid not in self.only:
                continue
            if log_ns - self.t_pose.get(vid, -every) < every * 0.9:
                continue
            self.t_pose[vid] = log_ns
            topic = f"{keys.arena_root(self.arena)}/vehicle/{vid}/pose"
            x, y, z, qw, qx, qy, qz = row[:7]
            self.log.write_pose(topic, log_ns, x, y, z, qw, qx, qy, qz)
            self.stats.written[topic] += 1

    def close(self) -> None:
        """Finish the file first (a stopping arena may take the router down with it, and an
        undeclaration can then wait), then let go of the subscriptions."""
        self.closing = True
        self.drain()
        self.log.close()
        undeclare_quietly(*self.subs, self.alive)

    def report(self) -> str:
        """What it wrote: messages and gaps per kind of channel, bytes, rejected."""
        by_kind: dict[str, list[int]] = {}
        for topic, n in self.stats.written.items():
            kind = _kind(topic)
            k = by_kind.setdefault(kind, [0, 0, 0])
            k[0] += n
            k[1] += 1
        for topic, g in self.stats.gaps.items():
            by_kind.setdefault(_kind(topic), [0, 0, 0])[2] += g
        secs = time.monotonic() - self.t_start
        lines = [f"arena record: {self.log.path}: {secs:.1f} s, {self.log.bytes} bytes of messages"]
        for kind in sorted(by_kind):
            n, ch, g = by_kind[kind]
            lines.append(f"  {kind:<10} {n:>9} messages on {ch:>4} channels, {g} lost (seq gaps)")
        rejected = sum(self.stats.rejected.values())
        lines.append(f"  dropped: {sum(self.stats.gaps.values())} lost, {rejected} rejected")
        return "\n".join(lines)


def _route(key: str) -> tuple[str | None, str]:
    """What a key carries: (telemetry | cmd | update, vehicle id), (truth | telemetry batch |
    cmd batch | update batch, source), (mocap, ""),
    (fault, ""), or (None, "") for anything else."""
    parts = key.split("/")
    if len(parts) == 5 and parts[2] == "vehicle" and parts[4] in KINDS:
        return parts[4], parts[3]
    if len(parts) == 5 and parts[2] == "batch":
        if parts[4] == "truth":
            return "truth", parts[3]
        if parts[4] == "mocap":
            return "mocap", ""
        if parts[4] in ("telemetry", "cmd", "update"):
            return f"{parts[4]} batch", parts[3]
    if len(parts) >= 3 and parts[2] == "fault":
        return "fault", ""
    return None, ""


def _kind(topic: str) -> str:
    parts = topic.split("/")
    if len(parts) >= 5 and parts[2] in ("vehicle", "batch"):
        return parts[4] if parts[2] == "vehicle" else f"{parts[4]} batch"
    return parts[2] if len(parts) > 2 else topic


def run(
    connect: list[str] | None,
    arena: str,
    path: str,
    vehicles: list[str] | None = None,
    duration: float = 0.0,
    credential=None,
    log=sys.stderr,
) -> int:
    """Record until SIGINT/SIGTERM (or ``duration`` s); print what was written.

    It runs at the real-time priority of the arena's other Zenoh threads (below the vehicles'
    800 Hz loops), as the mocap service does: a recorder at the default priority gets only what
    the fleet leaves over, and its subscriptions fall behind and lose messages."""
    realtime(rt_priority() // 2)
    session = zs.open_session(connect=connect, credential=credential)
    rec = Recorder(session, arena, path, vehicles)
    stop = SignalStop()
    print(f"arena record: recording arena {arena} to {path} (Ctrl-C stops)", file=log, flush=True)
    t0 = time.monotonic()
    try:
        while not stop.flag:
            if rec.drain() == 0:
                time.sleep(0.005)
            if duration and time.monotonic() - t0 >= duration:
                break
    finally:
        rec.close()  # the file first: a second SIGTERM then only sets the flag again
        stop.restore()
        session.close()
        print(rec.report(), file=log, flush=True)
    return 0
