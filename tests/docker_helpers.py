"""Compose projects of the arena on the real Docker engine, for tests/test_docker*.py.

A :class:`Project` is one `docker compose -p <name>` project of this repository's files, with the
test's own override publishing the router's 7447 on a free loopback port, so the test watches the
fleet as an observer (its credential read from the project's state volume) through a port that
outlives router restarts. :meth:`Project.down` removes its containers, networks and volumes, also
after a failure. :data:`REASON` is why these tests cannot run here (None: they can).
"""

from __future__ import annotations

import collections
import importlib.metadata
import io
import math
import os
import shutil
import subprocess
import tarfile
import threading
import time
from pathlib import Path

import pytest
import zenoh

from channels import credentials, keys
from channels import messages as msg
from channels import session as zs
from tests.live_helpers import free_port

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
IMAGE = "zenoh-arena:latest"
VERSION = importlib.metadata.version("eclipse-zenoh")
CACHE = Path(os.environ.get("ARENA_CACHE", "/var/cache/zenoh-arena"))
ZENOHD = Path(os.environ.get("ARENA_ZENOHD") or CACHE / f"zenohd-{VERSION}" / "bin" / "zenohd")
"""The stock router docker/zenohd.sh builds (its default cache)."""


def compose_tool() -> list[str] | None:
    """`docker compose` (v2) if the engine's client has it, else `docker-compose` (v1)."""
    if shutil.which("docker"):
        r = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
        if r.returncode == 0:
            return ["docker", "compose"]
    return ["docker-compose"] if shutil.which("docker-compose") else None


def _reason() -> str | None:
    if shutil.which("docker") is None:
        return "no docker client on this machine"
    r = subprocess.run(["docker", "info", "-f", "{{.ServerVersion}}"], capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    if r.returncode != 0:
        return "no Docker engine answers: " + (r.stderr.strip().splitlines() or ["?"])[-1][:120]
    if compose_tool() is None:
        return "no Compose tool (docker compose or docker-compose)"
    return None


REASON = _reason()
MARKS = [
    pytest.mark.docker,
    pytest.mark.live,
    pytest.mark.skipif(REASON is not None, reason=REASON or ""),
]
"""The marks of every test module that runs the compose files."""
STUMBLES = """Docker's own work (an exec, a kill) can hold a vehicle's loop or the ground station
past the 50 ms timeouts on two saturated cores even with real time: a vehicle enters the
emergency hover for a few ms and is back under offboard control at once. The tests allow those
stumbles, and no more: no vehicle may land."""

RT_GROUPS = Path("/sys/fs/cgroup/cpu/cpu.rt_runtime_us")
"""Present on a cgroup-v1 kernel with real-time group scheduling: there a container takes
SCHED_FIFO only within a real-time budget (docker/realtime.sh, docker/compose.realtime.yaml)."""
REALTIME = {"compose.yaml": "compose.realtime.yaml",
            "compose.vehicles.yaml": "compose.vehicles.realtime.yaml"}  # fmt: skip
"""The real-time override of each base file, used where :data:`RT_GROUPS` exists, as a user of
such a host would (docs/live.md#docker)."""
_rt_budget: list[str] = []


def realtime_budget() -> None:
    """docker/realtime.sh once per test session: Docker's parent cgroup gets a real-time budget."""
    if _rt_budget:
        return
    r = subprocess.run([str(DOCKER / "realtime.sh")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    _rt_budget.append(r.stderr.strip())


NICE = ["nice", "-n", "19"]
"""The Compose client, run by the tests at the lowest priority: Compose v1 is a Python program
that spends seconds of CPU on each call (an `exec` takes about 4 s), and where the containers get
no real time it would take that CPU from the fleet (docs/live.md#docker). A user's `docker compose
exec` costs the same; Compose v2 (a Go plugin) much less."""
TRACK = 7200  # telemetry kept per vehicle for a failure message: 240 s at 30 Hz

_built: list[float] = []


def build_images() -> float:
    """docker/images.sh, once per test session (the base is reused while its recipe holds); its
    wall time, s."""
    if _built:
        return _built[0]
    t0 = time.monotonic()
    r = subprocess.run([str(DOCKER / "images.sh")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    print(r.stderr.strip())
    _built.append(time.monotonic() - t0)
    return _built[0]


class Project:
    """One compose project: ``files`` (names in docker/), plus the test's router-port override."""

    def __init__(self, name: str, tmp: Path, files=("compose.yaml",), env=None, publish=True):
        self.name = name
        self.tmp = Path(tmp)
        self.port = free_port()
        self.env = {**os.environ, "ARENA_DASHBOARD_PORT": str(free_port()), **(env or {})}
        if RT_GROUPS.exists():
            realtime_budget()
            files = [*files, *(REALTIME[f] for f in files if f in REALTIME)]
        self.files = [str(DOCKER / f) for f in files]
        if publish:
            over = self.tmp / f"{name}-router-port.yaml"
            over.write_text(f'services:\n  router:\n    ports: ["127.0.0.1:{self.port}:7447"]\n')
            self.files.append(str(over))
        self.session: zenoh.Session | None = None
        self.tel: dict[str, msg.Telemetry] = {}
        self.alive: set[str] = set()
        self.gone: dict[str, float] = {}  # vehicle id -> monotonic time its token went
        self.track: dict[str, collections.deque] = {}  # vehicle id -> its latest telemetry
        self._lock = threading.Lock()
        self._handles: list = []

    # ------------------------------------------------------------------ compose
    def compose(self, *args: str, check: bool = True, timeout: float = 300) -> str:
        argv = [*NICE, *compose_tool(), "-p", self.name]
        for f in self.files:
            argv += ["-f", f]
        r = subprocess.run([*argv, *args], cwd=ROOT, env=self.env, capture_output=True,
                           text=True, timeout=timeout)  # fmt: skip
        if check:
            assert r.returncode == 0, f"compose {' '.join(args)}:\n{r.stdout}\n{r.stderr}"
        return r.stdout + r.stderr

    def container(self, service: str, n: int = 1) -> str:
        """The id of replica ``n`` of ``service`` (any Compose version's naming)."""
        out = subprocess.run(
            ["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={self.name}",
             "--filter", f"label=com.docker.compose.service={service}",
             "--filter", f"label=com.docker.compose.container-number={n}"],
            capture_output=True, text=True, check=True,
        ).stdout.split()  # fmt: skip
        assert len(out) == 1, (service, n, out)
        return out[0]

    def inspect(self, cid: str, fmt: str) -> str:
        return subprocess.run(["docker", "inspect", "-f", fmt, cid], capture_output=True,
                              text=True, check=True).stdout.strip()  # fmt: skip

    def crash(self, service: str, n: int = 1) -> None:
        """SIGKILL the container's main process from the host, as a crash would: Docker's restart
        policy then starts it again (`docker kill` is an operator's stop, and is not restarted)."""
        os.kill(int(self.inspect(self.container(service, n), "{{.State.Pid}}")), 9)

    def state_dir(self) -> Path:
        """A copy of the project's state volume (its credentials), read through a container."""
        out = self.tmp / f"{self.name}-state"
        if not out.exists():
            vol = f"{self.name}_state"
            tar_out = ["tar", "-C", "/state", "-c", "."]
            r = subprocess.run(["docker", "run", "--rm", "-v", f"{vol}:/state:ro", IMAGE, *tar_out],
                               capture_output=True, check=True)  # fmt: skip
            out.mkdir()
            with tarfile.open(fileobj=io.BytesIO(r.stdout)) as tar:
                tar.extractall(out, filter="data")
            os.chmod(out, 0o700)
        return out

    def exec(self, service: str, *argv: str) -> subprocess.CompletedProcess:
        args = [*NICE, *compose_tool(), "-p", self.name]
        for f in self.files:
            args += ["-f", f]
        return subprocess.run([*args, "exec", "-T", service, *argv], cwd=ROOT, env=self.env,
                              capture_output=True, text=True, timeout=120)  # fmt: skip

    def down(self) -> None:
        """Keep the project's logs (tmp/<name>.log), then remove everything it made."""
        (self.tmp / f"{self.name}.log").write_text(self.compose("logs", "--no-color", check=False))
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
            self.session = None
        self.compose("down", "-v", "--remove-orphans", "-t", "5", check=False)

    # ------------------------------------------------------------------ watching
    def observe(self, arena: str = "fma") -> None:
        """An observer's session through the published router port: telemetry and tokens."""
        cred = credentials.load(self.state_dir()).for_role("observer", arena)
        deadline = time.monotonic() + 120
        while True:
            try:
                self.session = zs.open_session(
                    connect=[f"tcp/127.0.0.1:{self.port}"], timeout_ms=3000, credential=cred
                )
                break
            except Exception:
                assert time.monotonic() < deadline, "the router never admitted the observer"
                time.sleep(0.5)

        def on_tel(s: zenoh.Sample) -> None:
            try:
                t = msg.decode(s.payload.to_bytes(), msg.Telemetry)
            except msg.RejectedMessage:
                return
            with self._lock:
                self.tel[t.id] = t
                self.track.setdefault(t.id, collections.deque(maxlen=TRACK)).append(t)

        def on_alive(s: zenoh.Sample) -> None:
            try:
                role, vid = keys.parse_alive(s.key_expr, arena)
            except ValueError:
                return
            if role != "vehicle":
                return
            with self._lock:
                if zs.is_put(s):
                    self.alive.add(vid)
                else:
                    self.alive.discard(vid)
                    self.gone[vid] = time.monotonic()

        self._handles = [
            self.session.declare_subscriber(keys.telemetry(arena, "*"), on_tel),
            self.session.liveliness().declare_subscriber(
                keys.alive(arena, "vehicle", "*"), on_alive, history=True
            ),
        ]

    def flying(self, ids, z: float = 0.7) -> bool:
        with self._lock:
            return all(
                v in self.tel and self.tel[v].phase == "offboard" and self.tel[v].z > z for v in ids
            )

    def settled(self, ids, hold: float = 3.0):
        """A predicate for :meth:`wait`: ``ids`` have been in offboard flight without a break
        for ``hold`` s, so a fleet caught just as its fail-safe hands control back (and about to
        fly off) does not pass for one flying again."""
        since = [math.inf]

        def pred() -> bool:
            now = time.monotonic()
            if not self.flying(ids):
                since[0] = math.inf
                return False
            since[0] = min(since[0], now)
            return now - since[0] >= hold

        return pred

    def entered(self, vid: str, phase: str, since: float) -> list[msg.Transition]:
        """vid's transitions into ``phase`` after its own time ``since``."""
        with self._lock:
            t = self.tel.get(vid)
            return [] if t is None else [x for x in t.transitions if x.dst == phase and x.t > since]

    def clock(self, vid: str) -> float:
        with self._lock:
            return self.tel[vid].t

    def tracks_of_the_grounded(self) -> str:
        """For a failure message: the last TRACK telemetry of each vehicle not in offboard
        flight, at 2 Hz (its estimate: position, yawed-frame velocity, roll, pitch, yaw; its phase
        and link ages), to see how it came down."""
        out = []
        with self._lock:
            tracks = {v: list(d) for v, d in self.track.items() if d[-1].phase != "offboard"}
        for vid, samples in sorted(tracks.items()):
            out.append(f"\n{vid}:")
            t_next = -math.inf
            for x in samples:
                if x.t < t_next and x is not samples[-1]:
                    continue
                t_next = x.t + 0.5
                out.append(
                    f"\n  {x.t:8.2f} {x.phase}/{x.reason} ({x.x:+.2f}, {x.y:+.2f}, {x.z:+.2f}) "
                    f"v ({x.vx:+.2f}, {x.vy:+.2f}, {x.vz:+.2f}) att ({x.phi:+.2f}, {x.theta:+.2f}, "
                    f"{x.psi:+.2f}) cmd {x.cmd_age:.2f} s "
                    f"upd {x.update_age:.2f} s mocap {int(x.mocap_ok)}"
                )
        return "".join(out)

    def ground_says(self) -> str:
        """The ground station's last words on vehicles it does not fly (out of control, or
        waiting on the floor and for what), for a failure message ("" in a project without
        one)."""
        logs = self.compose("logs", "--no-color", "--tail", "400", "offboard", check=False)
        said = [ln for ln in logs.splitlines() if "waits on the floor" in ln or "out of" in ln]
        return "".join(f"\n{ln}" for ln in said[-12:])

    def wait(self, pred, timeout: float, what: str, details=None) -> float:
        t0 = time.monotonic()
        while not pred():
            if time.monotonic() - t0 > timeout:
                with self._lock:
                    seen = {v: (t.phase, t.reason, round(t.z, 2)) for v, t in self.tel.items()}
                more = "" if details is None else f"\n{details()}"
                more += self.ground_says() + self.tracks_of_the_grounded()
                raise AssertionError(
                    f"timed out after {timeout} s waiting for {what}: {seen}{more}"
                )
            time.sleep(0.02)
        return time.monotonic() - t0
