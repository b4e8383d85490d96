"""Helpers for tests against the live fleet: real `arena` processes around a real router on
loopback, a free port per test, every process group killed at the end whatever happens.

Waiting. A live test never sleeps for a fixed time to let something happen: it polls the condition
it needs with a deadline (:func:`wait_for`, :meth:`LiveArena.wait`). A stretch of flight the test
needs (a settled hover, a lap, a window in which nothing may happen) is measured on the vehicles'
own clocks, the ``t`` of their telemetry (:meth:`LiveArena.run_on`, :meth:`LiveArena.holds`), so a
loaded host makes the test wait longer, never see less flight. The deadlines only bound a hang.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import zenoh

from arena.launcher import ARENA, wait_port
from channels import keys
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


class LiveArena:
    """Start `arena ...` processes in their own process groups; :meth:`close` kills them all."""

    def __init__(self, tmp: Path, arena: str = "fma", port: int | None = None):
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.arena = arena
        self.tmp = Path(tmp)
        self.procs: dict[str, subprocess.Popen] = {}
        self.session = None
        self._tel = self._truth = None
        self.tel: dict[str, msg.Telemetry] = {}
        self.tel_history: dict[str, list[msg.Telemetry]] = {}
        self.truth: dict[str, list[msg.Truth]] = {}

    # ------------------------------------------------------------------ processes
    def start(self, name: str, *args: str, connect: bool = True) -> subprocess.Popen:
        argv = [*ARENA, *args]
        if connect:
            argv += ["--connect", self.endpoint, "--arena", self.arena]
        log = open(self.tmp / f"{name}.log", "ab")
        p = subprocess.Popen(
            argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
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
    ) -> list[str]:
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
        self.observe(truth)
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
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
            self.session = None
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
    def observe(self, truth: bool = True) -> None:
        """Subscribe to every vehicle's telemetry (and truth, unless truth=False: a benchmark
        should not spend the CPU it measures on decoding 200 Hz poses)."""
        self.session = zs.open_session(connect=[self.endpoint])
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
                t = msg.decode(s.payload.to_bytes(), msg.Telemetry)
            except msg.RejectedMessage:
                continue  # a test's own garbage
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

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)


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
