"""`arena up`: the whole live arena as separate OS processes, supervised.

Router first (we wait until its port accepts connections), then the mocap service, the ground
station, N vehicles (``--per-process K`` hosts K per process) and the dashboard. Every child runs
in its own process group and is asked (Linux ``PR_SET_PDEATHSIG``) to receive SIGTERM if the
launcher itself dies, so no orphan survives. A child that exits while the arena is up is reported
on stderr with its exit status; Ctrl-C or SIGTERM stops every child (SIGTERM to its group,
SIGKILL after a grace period).
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass

from channels.runtime import SignalStop

GRACE = 5.0  # s between SIGTERM and SIGKILL on shutdown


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
    reported: bool = False

    @property
    def pid(self) -> int:
        return self.proc.pid if self.proc else -1


ARENA = [sys.executable, "-m", "arena"]
"""How `arena up` starts its children: ``ps`` shows ``python -m arena vehicle --id v03 ...``."""


def arena_argv(*args: str) -> list[str]:
    return [*ARENA, *args]


def spawn(child: Child, env: dict | None = None, stdout=None, stderr=None) -> Child:
    child.proc = subprocess.Popen(
        child.argv,
        start_new_session=True,  # own session and process group
        preexec_fn=_pdeathsig if sys.platform.startswith("linux") else None,
        env=env,
        stdout=stdout,
        stderr=stderr,
    )
    return child


def stop_group(proc: subprocess.Popen, grace: float = GRACE) -> int | None:
    """SIGTERM the child's process group, SIGKILL it after ``grace`` s; its exit status."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # whatever is left in the group
    except (ProcessLookupError, PermissionError):
        pass
    try:
        return proc.wait(2.0)
    except subprocess.TimeoutExpired:
        return None


def wait_port(host: str, port: int, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


ONE_EACH_UP_TO = 8
MAX_VEHICLE_PROCESSES = 4
"""Auto packing (bench/bench_fleet.py on this 2-core VM): each 800 Hz process costs ~3.5 % of a
core just to wake 800 times a second (a bare Python sleep loop), ~7.5 % with one vehicle, so one
process per vehicle keeps its schedule and p99 command latency < 5 ms up to 12 vehicles and
saturates the machine at 24, while 2-3 processes step 64 vehicles at ~2/3 of the machine
(p99 3.6 ms) and 7-8 processes at 50-64 vehicles sit at the 5 ms edge."""


def auto_per_process(
    vehicles: int, one_each_up_to: int = ONE_EACH_UP_TO, max_processes: int = MAX_VEHICLE_PROCESSES
) -> int:
    """Vehicles per process for ``per_process <= 0``: one each up to ``one_each_up_to`` vehicles
    (a killed process takes one vehicle down), beyond that spread evenly over ``max_processes``."""
    if vehicles <= one_each_up_to:
        return 1
    return -(-vehicles // max_processes)


def plan(
    vehicles: int,
    port: int,
    arena: str = "fma",
    mission: str = "circle",
    speed: float = 1.0,
    per_process: int = 1,
    dashboard: bool = True,
    dashboard_port: int = 8080,
    model: list[str] | None = None,
    seed: int = 0,
) -> list[Child]:
    """The children of `arena up`, in start order; ``per_process <= 0``: auto_per_process.

    ``model`` (the ``--model`` items, FILE.toml or KEY=VALUE) goes to every child that uses the
    error model: the vehicles fly it (with ``--seed`` for their draws), the ground station feeds
    its drag forward, the mocap service measures with its noise."""
    ep = f"tcp/127.0.0.1:{port}"
    common = ["--connect", ep, "--arena", arena]
    models = [a for item in model or [] for a in ("--model", item)]
    kids = [
        Child("router", arena_argv("router", "--listen", ep)),
        Child("mocap", arena_argv("mocap", *models, *common)),
        Child(
            "offboard",
            arena_argv("offboard", "--mission", mission, "--speed", str(speed), *models, *common),
        ),
    ]
    per = per_process if per_process > 0 else auto_per_process(vehicles)
    n = 0
    while n < vehicles:
        k = min(per, vehicles - n)
        vid = f"v{n + 1:02d}"
        name = vid if k == 1 else f"{vid}+{k - 1}"
        kids.append(
            Child(
                f"vehicle {name}",
                arena_argv(
                    "vehicle", "--id", vid, "--count", str(k), *models, "--seed", str(seed), *common
                ),
            )
        )
        n += k
    if dashboard:
        kids.append(
            Child("dashboard", arena_argv("dashboard", "--port", str(dashboard_port), *common))
        )
    return kids


def up(
    vehicles: int = 6,
    port: int = 7447,
    arena: str = "fma",
    mission: str = "circle",
    speed: float = 1.0,
    per_process: int = 0,
    dashboard: bool = True,
    duration: float = 0.0,
    log=sys.stderr,
    dashboard_port: int = 8080,
    model: list[str] | None = None,
    seed: int = 0,
) -> int:
    kids = plan(
        vehicles, port, arena, mission, speed, per_process, dashboard, dashboard_port, model, seed
    )
    stop = SignalStop()
    status = 0
    started: list[Child] = []
    try:
        router = spawn(kids[0])
        started.append(router)
        if not wait_port("127.0.0.1", port, 15.0):
            print(f"arena up: router did not open port {port}", file=log, flush=True)
            return 1
        for c in kids[1:]:
            if stop.flag:
                break
            started.append(spawn(c))
        print(
            f"arena up: {len(started)} processes on tcp/127.0.0.1:{port} "
            f"({vehicles} vehicles, mission {mission}); Ctrl-C stops all",
            file=log,
            flush=True,
        )
        t_end = time.monotonic() + duration if duration > 0 else None
        while not stop.flag:
            time.sleep(0.2)
            for c in started:
                rc = c.proc.poll()
                if rc is not None and not c.reported:
                    c.reported = True
                    status = 1
                    how = f"killed by signal {-rc}" if rc < 0 else f"exited with status {rc}"
                    print(f"arena up: {c.name} (pid {c.pid}) {how}", file=log, flush=True)
            if all(c.reported for c in started):
                print("arena up: every process has exited", file=log, flush=True)
                break
            if t_end is not None and time.monotonic() >= t_end:
                break
    finally:
        # vehicles first (so their last telemetry goes out), the router last
        for c in reversed(started):
            if c.proc.poll() is None:
                try:
                    os.killpg(c.proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for c in reversed(started):
            stop_group(c.proc)
        stop.restore()
        print("arena up: stopped", file=log, flush=True)
    return status if not stop.flag else 0
