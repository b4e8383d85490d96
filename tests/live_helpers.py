"""Helpers for tests against the live fleet: real `arena` processes around a real router on
loopback, a free port per test, every process group killed at the end whatever happens.

Waiting. A live test never sleeps for a fixed time to let something happen: it polls the condition
it needs with a deadline (:func:`wait_for`, :meth:`LiveArena.wait`). A stretch of flight the test
needs (a settled hover, a lap, a window in which nothing may happen) is measured on the vehicles'
own clocks, the ``t`` of their telemetry (:meth:`LiveArena.run_on`, :meth:`LiveArena.holds`), so a
loaded host makes the test wait longer, never see less flight. The deadlines only bound a hang.

Security. The arena is secure, as by default: each test has its own state directory
(credentials), every process finds its credential there, and the test's own sessions are users
of the roles they need (an operator to watch and inject faults; a key's writer to put on it).
"""

from __future__ import annotations

import math
import os
import re
import secrets
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import zenoh

from arena.launcher import ARENA, wait_port
from channels import credentials, keys
from channels import messages as msg
from channels import session as zs

ROOT = Path(__file__).resolve().parent.parent


def wait_for(predicate, timeout: float, what: str, poll: float = 0.02, details=None):
    """Poll ``predicate()`` until it returns a true value, and return that value. After
    ``timeout`` seconds, fail with an AssertionError naming ``what`` it waited for, followed by
    ``details()`` when given (logs, the state seen)."""
    end = time.monotonic() + timeout
    while True:
        got = predicate()
        if got:
            return got
        if time.monotonic() > end:
            extra = "" if details is None else "\n" + str(details())
            raise AssertionError(f"timed out after {timeout} s waiting for {what}{extra}")
        time.sleep(poll)  # the polling interval, not a wait for anything


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Viewer:
    """A viser client on the dashboard at ``port``, as a browser's page opens one: its websocket,
    whose messages a thread reads and counts. The dashboard draws only while one is connected."""

    def __init__(self, port: int):
        import msgspec
        import viser
        from viser._messages import ViewerCameraMessage
        from websockets.sync.client import connect

        self.ws = connect(
            f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None
        )
        # the server counts a client connected from its first camera pose, as a page sends it
        camera = ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, -10.0, 5.0), fov=1.3, near=0.01, far=100.0,
            image_height=800, image_width=1280, look_at=(0.0, 0.0, 1.0), up_direction=(0, 0, 1.0),
        )  # fmt: skip
        self.ws.send(msgspec.msgpack.encode(camera.as_serializable_dict()))
        self.received = 0
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for _ in self.ws:
                self.received += 1
        except Exception:
            pass  # closed

    def close(self) -> None:
        self.ws.close()
        self._thread.join(5)


class ArenaUp:
    """`python -m arena up --vehicles N ...` on a free router port, as a user runs it, with its
    own state directory; ``flying`` is set once it reports every vehicle in offboard flight.
    :meth:`stop` sends Ctrl-C (SIGINT) and waits."""

    def __init__(self, vehicles: int, *args: str, state: Path):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.env = {**os.environ, credentials.STATE_ENV: str(state), "PYTHONUNBUFFERED": "1"}
        argv = [*ARENA, "up", "--vehicles", str(vehicles), "--router-port", str(self.port), *args]
        self.proc = subprocess.Popen(argv, cwd=ROOT, env=self.env, stderr=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL, text=True)  # fmt: skip
        self.lines: list[str] = []
        self.flying = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line)
            if re.search(r"all \d+ vehicles in offboard flight", line):
                self.flying.set()

    def wait_flying(self, timeout: float = 300.0) -> None:
        t0 = time.monotonic()
        while not self.flying.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout:
                raise RuntimeError("arena up did not fly:\n" + "".join(self.lines[-20:]))

    def tool(self, *args: str) -> list[str]:
        """The argv of `arena <args>` against this arena."""
        return [*ARENA, *args, "--connect", self.endpoint]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def run_tool(argv: list[str], env: dict) -> subprocess.CompletedProcess:
    """An `arena` tool run to its end (30 s at most), its output captured; it must succeed."""
    out = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    return out


class LiveArena:
    """Start `arena ...` processes in their own process groups; :meth:`close` kills them all."""

    def __init__(
        self,
        tmp: Path,
        arena: str = "fma",
        port: int | None = None,
        hosts: list[list[str]] = (),
        insecure: bool = False,
    ):
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.arena = arena
        self.tmp = Path(tmp)
        self.insecure = insecure
        self.state = self.tmp / "state"
        self.store = None if insecure else credentials.ensure(self.state, hosts)
        self.env = {**os.environ, credentials.STATE_ENV: str(self.state)}
        self.procs: dict[str, subprocess.Popen] = {}
        self.session = None
        self.sessions: dict[str, zenoh.Session] = {}  # by user, for put()
        self._tel = self._truth = None
        self._batched = False
        self.tel: dict[str, msg.Telemetry] = {}
        self.tel_history: dict[str, list[msg.Telemetry]] = {}
        self.truth: dict[str, list[msg.Truth]] = {}

    # ------------------------------------------------------------------ processes
    def start(self, name: str, *args: str, connect: bool = True) -> subprocess.Popen:
        argv = [*ARENA, *args]
        if connect:
            argv += ["--connect", self.endpoint, "--arena", self.arena]
        if self.insecure:
            argv += ["--insecure"]
        log = open(self.tmp / f"{name}.log", "ab")
        p = subprocess.Popen(
            argv,
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=self.env,
        )
        log.close()
        self.procs[name] = p
        return p

    def start_router(self) -> None:
        self.start("router", "router", "--listen", self.endpoint, connect=False)
        assert wait_port("127.0.0.1", self.port, 15.0), self.log("router")

    def start_fleet(
        self,
        n: int,
        mission: str = "hover",
        per_process: int = 1,
        offboard_args: tuple = (),
        truth: bool = True,
        batched: bool = False,
    ) -> list[str]:
        if self.store is not None and per_process > 1:  # their hosts' users, before the router
            hosts = [
                [f"v{j + 1:02d}" for j in range(i, min(i + per_process, n))]
                for i in range(0, n, per_process)
            ]
            self.store = credentials.ensure(self.state, hosts)
        self.start_router()
        self.start("mocap", "mocap")
        self.start("offboard", "offboard", "--mission", mission, *offboard_args)
        ids = []
        i = 0
        while i < n:
            k = min(per_process, n - i)
            vid = f"v{i + 1:02d}"
            self.start(vid, "vehicle", "--id", vid, "--count", str(k))
            ids += [f"v{j + 1:02d}" for j in range(i, i + k)]
            i += k
        self.observe(truth, batched)
        return ids

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs[name]
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            pass
        if sig in (signal.SIGKILL, signal.SIGTERM):
            p.wait(10)

    def alive(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def log(self, name: str) -> str:
        try:
            return (self.tmp / f"{name}.log").read_text(errors="replace")[-4000:]
        except OSError:
            return ""

    def logs(self) -> str:
        return "\n".join(f"--- {n} ---\n{self.log(n)}" for n in self.procs)

    def close(self) -> None:
        for s in [self.session, *self.sessions.values()]:
            if s is not None:
                try:
                    s.close()
                except Exception:
                    pass
        self.session = None
        self.sessions = {}
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        end = time.monotonic() + 5.0
        for p in self.procs.values():
            try:
                p.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass

    # ------------------------------------------------------------------ observing
    def observe(self, truth: bool = True, batched: bool = False) -> None:
        """Subscribe to every vehicle's telemetry (and truth, unless truth=False: a benchmark
        should not spend the CPU it measures on decoding 200 Hz poses): on the per-vehicle keys,
        or with ``batched`` on the vehicle processes' batches, as the ground station and the
        dashboard do (a benchmark: the per-vehicle keys cost every process K puts more)."""
        self.session = self.session_as("operator")
        self._batched = batched
        if batched:  # a benchmark's: the newest batches only, so that a starved observer (a
            # saturated machine) never falls minutes behind; steps and late steps are counters
            self._tel = self.session.declare_subscriber(
                keys.batch(self.arena, "*", "telemetry"), zenoh.handlers.RingChannel(2048)
            )
        else:
            self._tel = self.session.declare_subscriber(
                keys.telemetry(self.arena, "*"), zenoh.handlers.FifoChannel(100_000)
            )
        if truth:
            self._truth = self.session.declare_subscriber(
                keys.truth(self.arena, "*"), zenoh.handlers.FifoChannel(200_000)
            )

    def pump(self) -> None:
        while (s := self._tel.try_recv()) is not None:
            try:
                if self._batched:
                    rows = msg.decode(s.payload.to_bytes(), msg.TelemetryBatch).rows
                else:
                    rows = [msg.decode(s.payload.to_bytes(), msg.Telemetry)]
            except msg.RejectedMessage:
                continue  # a test's own garbage
            for t in rows:
                self.tel[t.id] = t
                self.tel_history.setdefault(t.id, []).append(t)
        while self._truth is not None and (s := self._truth.try_recv()) is not None:
            vid, _ = keys.parse(s.key_expr)
            try:
                tr = msg.decode(s.payload.to_bytes(), msg.Truth)
            except msg.RejectedMessage:
                continue
            self.truth.setdefault(vid, []).append(tr)

    def seen(self) -> str:
        """What the test has seen so far (for failure messages): phases and heights, the logs."""
        tel = {k: (v.phase, v.reason, round(v.z, 2)) for k, v in self.tel.items()}
        return f"telemetry: {tel}\n{self.logs()}"

    def wait(self, pred, timeout: float, what: str = "condition", poll: float = 0.05) -> float:
        """Wait until pred() (after pumping) is true; the time it took. Fails with the logs."""
        t0 = time.monotonic()

        def pumped():
            self.pump()
            return pred()

        wait_for(pumped, timeout, what, poll=poll, details=self.seen)
        return time.monotonic() - t0

    def run_on(self, ids, seconds: float, what: str = "", timeout: float | None = None) -> None:
        """Wait until every vehicle of ``ids`` has run ``seconds`` further on its own clock (the
        ``t`` of its telemetry) than at the call: flight that really happened, however slowly
        this host runs. Fails (with the logs) if one stops reporting."""
        self.pump()
        start = {v: self.tel[v].t for v in ids}
        self.wait(
            lambda: all(self.tel[v].t >= start[v] + seconds for v in ids),
            30.0 + 3.0 * seconds if timeout is None else timeout,
            what or f"{seconds} s more of {list(ids)} on their own clocks",
        )

    def holds(self, pred, ids, seconds: float, what: str, timeout: float | None = None) -> None:
        """Check pred() (after pumping) at every poll while every vehicle of ``ids`` runs
        ``seconds`` further on its own clock; fail as soon as it is false."""

        def check() -> bool:
            assert pred(), f"no longer true: {what}\n{self.seen()}"
            return True

        self.pump()
        check()
        start = {v: self.tel[v].t for v in ids}
        self.wait(
            lambda: check() and all(self.tel[v].t >= start[v] + seconds for v in ids),
            30.0 + 3.0 * seconds if timeout is None else timeout,
            f"{seconds} s of {list(ids)} on their own clocks while: {what}",
        )

    def clock(self, vid: str) -> float:
        """The vehicle's own clock at its latest telemetry."""
        self.pump()
        return self.tel[vid].t

    def entered(self, vid: str, phase: str, since: float, reason: str | None = None) -> bool:
        """Has vid logged a transition into phase after its own time since (any sampling)?"""
        t = self.tel.get(vid)
        return t is not None and any(
            tr.dst == phase and tr.t > since and (reason is None or tr.reason == reason)
            for tr in t.transitions
        )

    def phases(self, ids) -> dict[str, str]:
        return {i: self.tel[i].phase if i in self.tel else "?" for i in ids}

    def all_flying(self, ids, z: float = 0.7) -> bool:
        return all(
            i in self.tel
            and self.tel[i].phase == "offboard"
            and self.tel[i].z > z
            and (self._truth is None or (self.truth.get(i) and self.truth[i][-1].z > z))
            for i in ids
        )

    def credential(self, role: str, ids: list[str] | None = None):
        return None if self.store is None else self.store.for_role(role, self.arena, ids)

    def session_as(self, role: str, ids: list[str] | None = None) -> zenoh.Session:
        """A new client session of this test, as a user of ``role`` (closed by :meth:`close`)."""
        cred = self.credential(role, ids)
        s = zs.open_session(connect=[self.endpoint], credential=cred)
        self.sessions[f"{role}-{len(self.sessions)}"] = s
        return s

    def writer(self, key: str) -> zenoh.Session:
        """A session of the role that may put on ``key`` (what the key's real writer is)."""
        parts = str(key).split("/")
        if parts[2] == "vehicle" and parts[4] in ("telemetry", "truth"):
            role, ids = "vehicle", [parts[3]]
        elif parts[2] == "vehicle":
            role, ids = "ground", None
        elif parts[2] == "mocap" or parts[3:] == [keys.MOCAP_SOURCE, "mocap"]:
            role, ids = "mocap", None
        elif parts[2] == "batch" and parts[4] in ("cmd", "update"):
            role, ids = "ground", None
        elif parts[2] == "batch":
            role, ids = "vehicle", [parts[3]]
        else:
            role, ids = "operator", None
        name = f"writer-{role}-{ids}"
        if name not in self.sessions:
            self.sessions[name] = zs.open_session(
                connect=[self.endpoint], credential=self.credential(role, ids)
            )
        return self.sessions[name]

    def put(self, key: str, payload: bytes) -> None:
        """Put on ``key`` as its writer's role would (the router's access control lets it)."""
        self.writer(key).put(key, payload)

    def take_lease(self, vid: str, owner: str = "test", take_over: bool = False) -> int:
        """Become vid's owner as a ground station would: alive as ``owner``, a lease request
        until vid's telemetry names us; the lease's token, for commands and updates."""
        s = self.writer(keys.lease(self.arena, vid))
        name = f"alive-{owner}"
        if name not in self.sessions:
            self.sessions[name] = s.liveliness().declare_token(
                keys.alive(self.arena, "offboard", owner)
            )
        token = secrets.randbelow(2**62 - 1) + 1
        req = msg.encode(msg.Lease(owner=owner, token=token, take_over=take_over))

        def granted() -> bool:
            s.put(keys.lease(self.arena, vid), req)
            return vid in self.tel and self.tel[vid].owner == owner

        self.wait(granted, 10.0, f"{vid}'s lease for {owner}", poll=0.1)
        return token


def speed(tr: msg.Truth) -> float:
    return math.sqrt(tr.vx**2 + tr.vy**2 + tr.vz**2)


def impact_speed(samples: list[msg.Truth]) -> float:
    """Speed at the last airborne truth sample before the vehicle came to rest on the floor."""
    last_air = None
    for s in samples:
        if s.z > 0.0:
            last_air = s
        elif last_air is not None:
            return speed(last_air)
    return math.nan
