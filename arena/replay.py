"""`arena replay FILE.mcap`: a recording republished in real time (or at ``--rate``) onto a
private arena, so `arena dashboard --arena replay-…` shows it as if it were live.

Every recorded wire message (telemetry, commands, updates, truth and mocap batches, fault
events) is put again, msgpack-encoded as the live processes put it, on its key with the arena
chunk replaced; liveliness tokens are declared and withdrawn as they were. The arena is
``replay-<recorded arena>`` unless ``--arena`` names another ``replay-…`` one: a replay never
writes on a live fleet's keys (leases are not recorded, so no vehicle would obey it anyway, but
its telemetry would mislead a ground station or an operator).

It publishes where it stands on ``arena/<replay arena>/replay/state`` (5 Hz) and obeys play,
pause, seek and rate on ``…/replay/control``: the dashboard's replay bar.

A campaign recording (trials.mcap) holds truth and the onboard estimate, not telemetry:
``--trial N`` replays its trial N, publishing the truth as the vehicle processes' truth batch and
the estimate and phase as telemetry, so the dashboard draws it like a live vehicle. A live
campaign's recording is the campaign's arena as `arena record` records it: ``--trial N`` replays
the flight that flew trial N (its parallel lanes with it).
"""

from __future__ import annotations

import math
import sys
import time

import msgspec
import zenoh
from mcap.reader import make_reader

from channels import faults, keys
from channels import flight_log as fl
from channels import messages as msg
from channels import session as zs
from channels.args import UsageError
from channels.credentials import REPLAY_PREFIX
from channels.runtime import SignalStop, undeclare_quietly

PREFIX = REPLAY_PREFIX
MAGIC = b"\x89MCAP0\r\n"  # the MCAP file signature


def replay_arena(name: str) -> str:
    """A replay arena's name: ``replay-<name>`` unless it is one already."""
    return name if name.startswith(PREFIX) else PREFIX + name


def open_recording(path: str):
    """(reader, file) of a complete recording; a bad file is one UsageError line."""
    try:
        f = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise UsageError(f"{path}: cannot read: {exc.strerror or exc}") from None
    magic = f.read(len(MAGIC))
    f.seek(0)
    try:
        reader = make_reader(f)
        summary = reader.get_summary()
    except Exception as exc:  # mcap raises several kinds for a foreign file
        f.close()
        if magic == MAGIC:
            raise UsageError(
                f"{path}: an MCAP file cut short (no footer: its recorder was killed?); "
                "its chunks can still be read, but it cannot be replayed"
            ) from None
        raise UsageError(f"{path}: not an MCAP recording ({_one_line(exc)})") from None
    if summary is None or not summary.channels:
        f.close()
        raise UsageError(f"{path}: not a complete MCAP recording (no summary: cut short?)")
    names = {s.name for s in summary.schemas.values()}
    if not any(n.startswith(fl.SCHEMA_PREFIX) for n in names):
        f.close()
        raise UsageError(f"{path}: not a zenoh-arena recording (schemas {sorted(names)[:3]})")
    return reader, f


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split())[:160]


def _arena_of(topic: str) -> str:
    parts = topic.split("/")
    return parts[1] if len(parts) > 1 and parts[0] == keys.ROOT else ""


class Replay:
    def __init__(self, session, path: str, arena: str | None, trial: int | None):
        self.session = session
        self.reader, self.file = open_recording(path)
        summary = self.reader.get_summary()
        topics = [c.topic for c in summary.channels.values()]
        recorded = sorted({_arena_of(t) for t in topics if _arena_of(t)})
        self.prefix = None
        self.window: tuple[int, int] | None = None  # a live trial's flight, log time ns
        if trial is not None:
            marker = self._trial(topics, trial)
            if marker is not None and marker.end_ns > 0:  # a live campaign's: its flight
                want = [_arena_of(marker.prefix)]
                self.window = (marker.start_ns, marker.end_ns)
            else:
                want = [a for a in recorded if a.endswith(f"-{trial:05d}")]
            if not want:
                raise UsageError(f"{path}: no trial {trial} in this recording")
            self.prefix = keys.arena_root(want[0])
            recorded = want
        elif len(recorded) != 1:
            raise UsageError(
                f"{path}: holds {len(recorded)} arenas (a campaign recording?): choose one "
                "with --trial N"
            )
        self.source = recorded[0]
        self.arena = keys.check_id(replay_arena(arena or self.source), "--arena")
        if not self.arena.startswith(PREFIX):
            raise UsageError(f"--arena {arena}: a replay's arena must start with {PREFIX!r}")
        self.tokens: dict[str, zenoh.LivelinessToken] = {}
        self.truth_seq = self.tel_seq = 0
        self.put = 0

    def key(self, topic: str) -> str:
        return keys.arena_root(self.arena) + topic[len(keys.arena_root(self.source)) :]

    def _trial(self, topics: list[str], index: int) -> fl.Trial | None:
        """The campaign's Trial message of row ``index``, if the recording marks its trials."""
        marks = [t for t in topics if t.endswith("/trial")]
        for schema, _, m in self.reader.iter_messages(topics=marks):
            if schema is not None and schema.name == fl.SCHEMA_PREFIX + "Trial":
                t = fl.decode(schema.name, m.data)
                if t.index == index:
                    return t
        return None

    def span(self) -> tuple[int, float]:
        """(first log time ns, duration s) of the recording (of a live trial: its flight)."""
        if self.window is not None:
            a, b = self.window
            return a, (b - a) / 1e9
        st = self.reader.get_summary().statistics
        return st.message_start_time, (st.message_end_time - st.message_start_time) / 1e9

    def messages(self, t_from: float, t_to: float):
        """(log time s from the start, topic, Struct) of the selected messages from ``t_from``,
        in time order."""
        start, _ = self.span()
        it = self.reader.iter_messages(log_time_order=True, starting_at=start + int(t_from * 1e9))
        for schema, channel, m in it:
            if self.prefix is not None and not channel.topic.startswith(self.prefix + "/"):
                continue
            if schema is None or schema.name == fl.POSE_SCHEMA_NAME:
                continue  # derived for viewers, not a wire message
            t = (m.log_time - start) / 1e9
            if t > t_to:
                break
            yield t, channel.topic, fl.decode(schema.name, m.data)

    def publish(self, topic: str, m) -> None:
        key = self.key(topic)
        if isinstance(m, fl.Liveliness):
            alive_key = self.key(m.key) if m.key.startswith(keys.ROOT + "/") else m.key
            if m.alive and alive_key not in self.tokens:
                self.tokens[alive_key] = zs.declare_alive(self.session, alive_key)
            elif not m.alive and alive_key in self.tokens:
                undeclare_quietly(self.tokens.pop(alive_key))
            return
        if isinstance(m, msg.Truth):  # a campaign trial: its truth as a vehicle process's batch
            vid = topic.split("/")[3]
            self._alive(vid)
            row = (m.x, m.y, m.z, m.qw, m.qx, m.qy, m.qz, m.vx, m.vy, m.vz)
            self.truth_seq += 1
            batch = msg.TruthBatch(seq=self.truth_seq, t=m.t, ids=[vid], rows=[row])
            self.session.put(keys.batch(self.arena, vid, "truth"), msg.encode(batch))
        elif isinstance(m, fl.Estimate):
            vid = topic.split("/")[3]
            self._alive(vid)
            tel = _telemetry(vid, m, self.put)
            self.session.put(keys.telemetry(self.arena, vid), msg.encode(tel))
            self._telemetry(tel)
        elif isinstance(m, msg.Telemetry):  # on its own key (below), and as a process's batch
            self.session.put(key, msg.encode(m))
            self._telemetry(m)
        elif isinstance(m, faults.Fault | faults.Clear):
            self.session.put(key, faults.encode(m))
        elif isinstance(m, msgspec.Struct) and not isinstance(m, fl.Trial | msg.Transition):
            self.session.put(key, msg.encode(m))
        else:
            return
        self.put += 1

    def _telemetry(self, tel: msg.Telemetry) -> None:
        """A vehicle's telemetry as the batch of its process, which the dashboard reads."""
        self.tel_seq += 1
        batch = msg.TelemetryBatch(seq=self.tel_seq, rows=[tel])
        self.session.put(keys.batch(self.arena, tel.id, "telemetry"), msg.encode(batch))

    def _alive(self, vid: str) -> None:
        k = keys.alive(self.arena, "vehicle", vid)
        if k not in self.tokens:
            self.tokens[k] = zs.declare_alive(self.session, k)

    def close(self) -> None:
        undeclare_quietly(*self.tokens.values())
        self.tokens.clear()
        self.file.close()


def _telemetry(vid: str, e: fl.Estimate, seq: int) -> msg.Telemetry:
    """A campaign trial's estimate and phase as the telemetry a live vehicle would send."""
    lim = msg.MAX_SPEED
    return msg.Telemetry(
        seq=seq, id=vid, t=e.t, phase=e.phase, reason="replay",
        x=e.x, y=e.y, z=e.z,
        vx=min(max(e.vx, -lim), lim), vy=min(max(e.vy, -lim), lim), vz=min(max(e.vz, -lim), lim),
        phi=e.phi, theta=e.theta, psi=e.psi, cmd_age=0.0, update_age=0.0,
        mocap_ok=e.phase == "offboard", rejected_cmd=0, rejected_update=0, rejected_decode=0,
        stale_cmd=0, steps=0, late_steps=0,
    )  # fmt: skip


class Player:
    """The playhead: recording time advancing at ``rate`` while not paused."""

    def __init__(self, t: float, rate: float):
        self.rate, self.paused = rate, False
        self._at(t)

    def _at(self, t: float) -> None:
        self.t0, self.wall0 = t, time.monotonic()

    def now(self) -> float:
        if self.paused:
            return self.t0
        return self.t0 + (time.monotonic() - self.wall0) * self.rate

    def seek(self, t: float) -> None:
        self._at(t)

    def set_rate(self, rate: float) -> None:
        self._at(self.now())
        self.rate = rate

    def pause(self, on: bool) -> None:
        if on != self.paused:
            self._at(self.now())
            self.paused = on


STATE_EVERY = 0.2  # s between replay state messages


def run(
    path: str,
    connect: list[str] | None,
    arena: str | None = None,
    rate: float = 1.0,
    loop: bool = False,
    t_from: float = 0.0,
    t_to: float = math.inf,
    trial: int | None = None,
    credential=None,
    log=sys.stderr,
) -> int:
    """Republish the recording until it ends (or forever with ``loop``), or SIGINT/SIGTERM,
    obeying the replay bar's controls meanwhile."""
    session = zs.open_session(connect=connect, credential=credential)
    rp = None
    stop = SignalStop()
    try:
        rp = Replay(session, path, arena, trial)
        _, duration = rp.span()
        t_end = min(t_to, duration)
        controls = zs.queue_subscriber(session, keys.replay(rp.arena, "control"), 64)
        state_key = keys.replay(rp.arena, "state")
        print(
            f"arena replay: {path} ({rp.source}, {duration:.1f} s) onto arena {rp.arena} at "
            f"{rate:g}x{', looping' if loop else ''}: `arena dashboard --arena {rp.arena}` "
            "shows it",
            file=log,
            flush=True,
        )
        player = Player(t_from, rate)
        stream = rp.messages(t_from, t_end)
        pending = next(stream, None)
        t_state = -math.inf
        while not stop.flag:
            while (c := controls.try_recv()) is not None:
                try:
                    ctl = msg.decode(c.payload.to_bytes(), msg.ReplayControl)
                except msg.RejectedMessage:
                    continue
                if ctl.action == "seek":
                    player.seek(min(ctl.value, t_end))
                    stream = rp.messages(player.now(), t_end)
                    pending = next(stream, None)
                elif ctl.action == "rate" and 0.01 <= ctl.value <= 100.0:
                    player.set_rate(ctl.value)
                else:
                    player.pause(ctl.action == "pause")
            now = player.now()
            while pending is not None and pending[0] <= now:
                rp.publish(pending[1], pending[2])
                pending = next(stream, None)
            if pending is None and not player.paused and now >= t_end:
                if not loop:
                    break
                player.seek(t_from)
                stream = rp.messages(t_from, t_end)
                pending = next(stream, None)
            if time.monotonic() - t_state >= STATE_EVERY:
                t_state = time.monotonic()
                st = msg.ReplayState(
                    source=path.rsplit("/", 1)[-1][-64:], t=min(max(now, 0.0), t_end),
                    duration=t_end if math.isfinite(t_end) else duration,
                    rate=player.rate, paused=player.paused,
                )  # fmt: skip
                session.put(state_key, msg.encode(st))
            due = pending[0] if pending is not None else now + 0.02
            wait = (due - now) / player.rate if not player.paused else 0.02
            time.sleep(min(max(wait, 0.0), 0.02))
    finally:
        stop.restore()
        if rp is not None:
            print(f"arena replay: {rp.put} messages put", file=log, flush=True)
            rp.close()
        session.close()
    return 0
