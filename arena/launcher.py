"""`arena up`: the whole live arena as separate OS processes, supervised.

The arena's credentials are created on first use (channels.credentials: a user per role and per
vehicle host, in the state directory), and the model kernels are compiled (or loaded from their
cache) once, here, before any child starts, so the children only load them. Then the router (we
wait until its port accepts connections), the mocap service, the ground station, N vehicles
(``--per-process K`` hosts K per process) and the dashboard, each its own process group
(arena.processes), each finding its own credential. The launcher reports the dashboard's address
and when every vehicle is in offboard flight. A child that exits while the arena is up is
reported and started again, after a backoff that doubles with each restart, up to
``MAX_RESTARTS`` within ``RESTART_WINDOW`` s (``--no-restart``: reported only); Ctrl-C or SIGTERM
stops every child.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable

from arena.processes import ARENA, Child, Children, arena_argv, port_taken, wait_port
from channels import credentials
from channels.runtime import SignalStop, realtime_allowed, rt_priority

__all__ = ["ARENA", "Child", "plan", "up", "wait_port", "compile_kernels"]

RESTART_BACKOFF = 0.5  # s before the first restart of a child; doubles with each restart
RESTART_BACKOFF_MAX = 8.0  # s
MAX_RESTARTS = 5  # restarts of one child within RESTART_WINDOW, then it stays down
RESTART_WINDOW = 60.0  # s
ONE_EACH_UP_TO = 8
MAX_VEHICLE_PROCESSES = 4
"""Auto packing: one process per vehicle up to 8 vehicles (a killed process takes one vehicle
down), beyond that the vehicles spread evenly over 4 processes (docs/performance.md: each 800 Hz
process costs a share of a core just to wake 800 times a second)."""


def auto_per_process(
    vehicles: int, one_each_up_to: int = ONE_EACH_UP_TO, max_processes: int = MAX_VEHICLE_PROCESSES
) -> int:
    """Vehicles per process for ``per_process <= 0``."""
    if vehicles <= one_each_up_to:
        return 1
    return -(-vehicles // max_processes)


def compile_kernels(log=sys.stderr) -> float:
    """Compile (or load from the cache) every kernel of the live processes, with a line per part;
    the seconds it took. The cache (vehicle/jit.py) is keyed by the model sources, so this costs
    time once per change of the model and the children then only load the kernels."""
    import vehicle.jit  # noqa: F401 (sets NUMBA_CACHE_DIR unless the environment did)

    t0 = time.monotonic()
    parts: list[tuple[str, Callable[[], None]]] = [
        ("vehicle (firmware, plant)", _warm_vehicle),
        ("ground station", _warm_ground),
        ("motion capture", _warm_mocap),
    ]
    print(f"arena: model kernels in {os.environ['NUMBA_CACHE_DIR']}", file=log, flush=True)
    for name, warm in parts:
        t = time.monotonic()
        warm()
        dt = time.monotonic() - t
        print(f"arena:   {name}: {'loaded' if dt < 1.0 else 'compiled'} in {dt:.1f} s", file=log)
    return time.monotonic() - t0


def _warm_vehicle() -> None:
    from arena import vehicle_process

    vehicle_process.warm_up()


def _warm_ground() -> None:
    from arena import ground
    from channels.link import warm_up

    ground.warm_up()
    warm_up()


def _warm_mocap() -> None:
    from mocap import service

    f = service.Subjects()
    service.measure_all(f.ms, f.mp, f.pos, f.quat, f.have, f.out, f.seen)


def plan(
    vehicles: int,
    router_port: int,
    arena: str = "fma",
    mission: str = "circle",
    speed: float = 1.0,
    per_process: int = 1,
    dashboard: bool = True,
    dashboard_port: int = 8080,
    model: list[str] | None = None,
    seed: int = 0,
    insecure: bool = False,
    firmware: str = "paper",
    record: str | None = None,
) -> list[Child]:
    """The children of `arena up`, in start order; ``per_process <= 0``: auto_per_process.

    ``model`` (the ``--model`` items, FILE.toml or KEY=VALUE) goes to every child that uses the
    error model: the vehicles fly it (with ``--seed`` for their draws), the ground station feeds
    its drag forward, the mocap service measures with its noise."""
    ep = f"tcp/127.0.0.1:{router_port}"
    secure = ["--insecure"] if insecure else []
    common = ["--connect", ep, "--arena", arena, *secure]
    models = [a for item in model or [] for a in ("--model", item)]
    kids = [
        Child("router", arena_argv("router", "--listen", ep, *secure)),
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
                    "vehicle",
                    "--id",
                    vid,
                    "--count",
                    str(k),
                    *models,
                    "--seed",
                    str(seed),
                    "--firmware",
                    firmware,
                    *common,
                ),
            )
        )
        n += k
    if dashboard:
        kids.append(
            Child("dashboard", arena_argv("dashboard", "--port", str(dashboard_port), *common))
        )
    if record is not None:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        out = os.path.join(record, f"arena-{arena}-{stamp}.mcap")
        kids.append(Child("recorder", arena_argv("record", "--out", out, *common)))
    return kids


def vehicle_hosts(kids: list[Child]) -> list[list[str]]:
    """The vehicle ids of each vehicle process among ``kids``."""
    from channels.identity import hosted_ids

    out = []
    for k in kids:
        if k.name.startswith("vehicle "):
            a = k.argv
            out.append(hosted_ids(a[a.index("--id") + 1], int(a[a.index("--count") + 1])))
    return out


def backoff(restarts: int) -> float:
    """Seconds before a child's next restart, after ``restarts`` restarts."""
    return min(RESTART_BACKOFF * 2.0**restarts, RESTART_BACKOFF_MAX)


class FlightWatch:
    """The launcher's own look at the fleet: how many vehicles report offboard flight."""

    def __init__(self, endpoint: str, arena: str, credential=None):
        from channels import keys
        from channels import session as zs

        self.arena = arena
        self.session = zs.open_session(connect=[endpoint], timeout_ms=5000, credential=credential)
        self.sub = zs.latest_subscriber(self.session, keys.batch(arena, "*", "telemetry"), 4096)
        self.phase: dict[str, str] = {}

    def others(self) -> list[str]:
        """The liveliness tokens alive in the arena now ("role/id"): before any child of ours
        starts, any is another arena's (a second `arena up` that lost the race for the port)."""
        from channels import keys
        from channels import session as zs

        found = zs.alive_keys(self.session, keys.alive(self.arena, "*", "*"), 1.0)
        return sorted("/".join(keys.parse_alive(k)) for k in found)

    def poll(self) -> int:
        from channels import messages as msg

        while (s := self.sub.try_recv()) is not None:
            try:
                tb = msg.decode(s.payload.to_bytes(), msg.TelemetryBatch)
            except msg.RejectedMessage:
                continue
            for tel in tb.rows:
                self.phase[tel.id] = tel.phase
        return sum(p == "offboard" for p in self.phase.values())

    def close(self) -> None:
        try:
            self.sub.undeclare()
            self.session.close()
        except Exception:
            pass


def up(
    vehicles: int = 6,
    router_port: int = 7447,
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
    state_dir: str | None = None,
    insecure: bool = False,
    restart: bool = True,
    firmware: str = "paper",
    record: str | None = None,
) -> int:
    t_start = time.monotonic()
    if port_taken("127.0.0.1", router_port):
        print(
            f"arena up: error: port {router_port} is taken (another arena?): "
            "choose one with --router-port",
            file=log,
            flush=True,
        )
        return 2
    kids = plan(
        vehicles,
        router_port,
        arena,
        mission,
        speed,
        per_process,
        dashboard,
        dashboard_port,
        model,
        seed,
        insecure,
        firmware,
        record,
    )
    watcher = None
    if not insecure:
        try:
            store = credentials.ensure(state_dir, hosts=vehicle_hosts(kids))
        except (credentials.CredentialError, OSError) as exc:
            print(f"arena up: error: credentials: {exc}", file=log, flush=True)
            return 2
        env = {**os.environ, credentials.STATE_ENV: str(store.path.resolve())}
        for k in kids:
            k.env = env
        watcher = store.for_role("observer", arena)
        print(f"arena up: credentials in {store.path}", file=log, flush=True)
    if rt_priority() > 0 and not realtime_allowed():
        print(
            "arena up: warning: no permission for real-time scheduling (run as root, or give "
            "CAP_SYS_NICE or an rtprio limit): any new process, an `arena status` included, may "
            "then delay the fleet's loops past their timeouts",
            file=log,
            flush=True,
        )
    stop = SignalStop()
    status = 0
    children = Children()
    watch = None
    try:
        compile_kernels(log)
        router = children.start(kids[0])
        if not wait_port("127.0.0.1", router_port, 15.0) or router.exited() is not None:
            print(f"arena up: router did not open port {router_port}", file=log, flush=True)
            return 1
        watch = FlightWatch(f"tcp/127.0.0.1:{router_port}", arena, watcher)
        others = watch.others()
        if others or router.exited() is not None:
            print(
                f"arena up: error: arena {arena} on port {router_port} already has live "
                f"processes ({', '.join(others[:4]) or 'its router is not ours'}): another "
                "arena up? choose another --router-port",
                file=log,
                flush=True,
            )
            return 2
        for c in kids[1:]:
            if stop.flag:
                break
            children.start(c)
        print(
            f"arena up: {len(children.children)} processes on tcp/127.0.0.1:{router_port} "
            f"({vehicles} vehicles, mission {mission}); Ctrl-C stops all",
            file=log,
            flush=True,
        )
        if dashboard:
            print(f"arena up: dashboard on http://127.0.0.1:{dashboard_port}", file=log, flush=True)
        flying = 0
        due: dict[str, float] = {}  # children to start again, and when
        t_end = time.monotonic() + duration if duration > 0 else math.inf
        while not stop.flag and time.monotonic() < t_end:
            time.sleep(0.2)
            if flying < vehicles:
                n = watch.poll()
                if n > flying and n == vehicles:
                    print(
                        f"arena up: all {vehicles} vehicles in offboard flight "
                        f"{time.monotonic() - t_start:.1f} s after start",
                        file=log,
                        flush=True,
                    )
                flying = n
            now = time.monotonic()
            for c in children.children:
                rc = c.exited()
                if rc is not None and not c.reported:
                    c.reported = True
                    status = 1
                    how = f"killed by signal {-rc}" if rc < 0 else f"exited with status {rc}"
                    recent = [t for t in c.restarts if now - t < RESTART_WINDOW]
                    if restart and len(recent) < MAX_RESTARTS:
                        due[c.name] = now + backoff(len(recent))
                        again = f"; starting it again in {due[c.name] - now:.1f} s"
                    else:
                        again = "" if not restart else f"; {MAX_RESTARTS} restarts: left down"
                    print(f"arena up: {c.name} (pid {c.pid}) {how}{again}", file=log, flush=True)
                if c.name in due and now >= due[c.name] and not stop.flag:
                    del due[c.name]
                    children.restart(c, now)
                    print(f"arena up: {c.name} started again (pid {c.pid})", file=log, flush=True)
            if not due and all(c.reported for c in children.children):
                print("arena up: every process has exited", file=log, flush=True)
                break
    finally:
        if watch is not None:
            watch.close()
        children.close()  # vehicles first (their last telemetry goes out), the router last
        stop.restore()
        print("arena up: stopped", file=log, flush=True)
    return status if not stop.flag else 0
