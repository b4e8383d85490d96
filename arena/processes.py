"""Child processes of `arena up` and of a live campaign, supervised the same way.

Every child runs in its own process group and is asked (Linux ``PR_SET_PDEATHSIG``) to receive
SIGTERM if its parent dies, so no orphan survives. :meth:`Children.close` stops them all: SIGTERM
to every group at once, then SIGKILL to any still there after a grace period.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ARENA = [sys.executable, "-m", "arena"]
"""How children are started: ``ps`` shows ``python -m arena vehicle --id v03 ...``."""

GRACE = 5.0  # s between SIGTERM and SIGKILL


def arena_argv(*args: str) -> list[str]:
    return [*ARENA, *args]


def _pdeathsig() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    reported: bool = False  # its exit has been reported
    stopped: bool = False  # we stopped it (its exit is no news)
    env: dict | None = None  # its environment (None: the parent's)
    restarts: list = field(default_factory=list)  # monotonic times it was started again

    @property
    def pid(self) -> int:
        return self.proc.pid if self.proc else -1

    def exited(self) -> int | None:
        """Its exit status if it has exited, else None."""
        return None if self.proc is None else self.proc.poll()


def spawn(child: Child, stdout=None, stderr=None) -> Child:
    child.proc = subprocess.Popen(
        child.argv,
        start_new_session=True,  # own session and process group
        preexec_fn=_pdeathsig if sys.platform.startswith("linux") else None,
        env=child.env,
        stdout=stdout,
        stderr=stderr,
    )
    return child


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def stop_group(proc: subprocess.Popen, grace: float = GRACE) -> int | None:
    """SIGTERM the child's process group, SIGKILL it after ``grace`` s; its exit status."""
    if proc.poll() is None:
        _signal_group(proc, signal.SIGTERM)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            pass
    _signal_group(proc, signal.SIGKILL)  # whatever is left in the group
    try:
        return proc.wait(2.0)
    except subprocess.TimeoutExpired:
        return None


def wait_port(host: str, port: int, timeout: float = 10.0) -> bool:
    """True once something accepts TCP connections on host:port (within ``timeout`` s)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def port_taken(host: str, port: int) -> bool:
    """True when something already listens on host:port."""
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


class Children:
    """The children of one parent, in start order; each logs to ``logdir/<name>.log`` (or to the
    parent's stdout/stderr without a logdir)."""

    def __init__(self, logdir: Path | None = None, grace: float = GRACE):
        self.logdir = logdir
        self.grace = grace
        self.children: list[Child] = []

    def start(self, child: Child) -> Child:
        if self.logdir is None:
            spawn(child)
        else:
            with open(self.logdir / f"{child.name}.log", "ab") as log:
                spawn(child, stdout=log, stderr=log)
        if child not in self.children:
            self.children.append(child)
        return child

    def restart(self, child: Child, now: float) -> Child:
        """Start a child that exited again (it keeps its place in the start order)."""
        child.restarts.append(now)
        child.reported = False
        return self.start(child)

    def stop(self, child: Child) -> int | None:
        child.stopped = True
        return None if child.proc is None else stop_group(child.proc, self.grace)

    def close(self) -> None:
        """Stop every child: SIGTERM to all (the last started first), then wait for each."""
        for c in reversed(self.children):
            c.stopped = True
            if c.proc is not None and c.proc.poll() is None:
                _signal_group(c.proc, signal.SIGTERM)
        for c in reversed(self.children):
            if c.proc is not None:
                stop_group(c.proc, self.grace)

    def pids(self) -> list[int]:
        return [c.pid for c in self.children if c.proc is not None]

    def dead(self) -> list[Child]:
        """Children that exited although we did not stop them."""
        return [c for c in self.children if not c.stopped and c.exited() is not None]

    def log(self, name: str, tail: int = 2000) -> str:
        if self.logdir is None:
            return ""
        try:
            return (self.logdir / f"{name}.log").read_text(errors="replace")[-tail:]
        except OSError:
            return ""
