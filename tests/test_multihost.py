"""Two hosts without Docker: Linux network namespaces joined by a veth pair.

The ground station (router, mocap, offboard) lives in one namespace; the vehicles and their own
router live in the other, the two routers linked across the veth. Cutting the veth is a radio
failure for every vehicle at once: each must enter the fail-safe within 100 ms and, if the link
comes back before its crash landing ends, return to offboard control; if not, land.

Both ends of the veth carry addresses of the loopback range (127.77.x.y, with route_localnet on),
so no traffic is ever addressed outside 127.0.0.0/8. Needs root and `ip netns`; skipped, with the
reason, where they are missing. Marked ``netns`` and, as it flies real `arena` processes, ``live``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from channels import credentials
from tests.live_helpers import wait_for

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
ARENA = [PY, "-m", "arena.cli"]


def _netns_unavailable() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "iproute2 (`ip`) is not installed"
    probe = f"zat{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` refused: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


pytestmark = [
    pytest.mark.netns,
    pytest.mark.live,
    pytest.mark.skipif((_reason := _netns_unavailable()) is not None, reason=str(_reason)),
]

# Telemetry probe run inside a namespace: prints one JSON line per telemetry sample it receives,
# stamped with the probe's CLOCK_MONOTONIC (shared by every namespace of the machine).
PROBE = r"""
import json, sys, time
import zenoh
from channels import credentials, keys, session
from channels import messages as msg
c = credentials.load().for_role("observer", "fma")
s = session.open_session("client", connect=[sys.argv[1]], credential=c)
sub = s.declare_subscriber(keys.vehicle("fma", "*", "telemetry"), zenoh.handlers.FifoChannel(4096))
while True:
    smp = sub.recv()
    try:
        t = msg.decode(smp.payload.to_bytes(), msg.Telemetry)
    except msg.RejectedMessage:
        continue
    print(json.dumps({"rx": time.monotonic(), "id": t.id, "t": t.t, "phase": t.phase,
                      "z": t.z, "tr": [[x.t, x.src, x.dst, x.reason] for x in t.transitions]}),
          flush=True)
"""


class Hosts:
    """Two namespaces, a veth between them, and the processes started in each."""

    def __init__(self, tmp: Path):
        tag = f"{os.getpid() % 10000}"
        self.gs, self.air = f"zgs{tag}", f"zair{tag}"
        self.dev_gs, self.dev_air = f"zg{tag}", f"za{tag}"
        self.ip_gs, self.ip_air = "127.77.0.1", "127.77.0.2"
        self.tmp = tmp
        self.procs: list[subprocess.Popen] = []
        # one state directory for both hosts (as a copy of it on each would be): the routers
        # link as its `router` user, every process finds its own credential
        self.state = credentials.ensure(tmp / "state", hosts=[["v01", "v02", "v03"]]).path
        self.env = {**os.environ, credentials.STATE_ENV: str(self.state)}

    def sh(self, *cmd: str) -> None:
        subprocess.run(cmd, check=True, capture_output=True)

    def up(self) -> None:
        for ns in (self.gs, self.air):
            self.sh("ip", "netns", "add", ns)
        self.sh("ip", "link", "add", self.dev_gs, "type", "veth", "peer", "name", self.dev_air)
        for ns, dev, ip in (
            (self.gs, self.dev_gs, self.ip_gs),
            (self.air, self.dev_air, self.ip_air),
        ):
            self.sh("ip", "link", "set", dev, "netns", ns)
            self.sh("ip", "-n", ns, "link", "set", "lo", "up")
            for conf in ("all", dev):
                self.sh("ip", "netns", "exec", ns, "sysctl", "-qw",
                        f"net.ipv4.conf.{conf}.route_localnet=1")  # fmt: skip
            self.sh("ip", "-n", ns, "addr", "add", f"{ip}/30", "dev", dev)
            self.sh("ip", "-n", ns, "link", "set", dev, "up")

    def link(self, up: bool) -> None:
        self.sh("ip", "-n", self.gs, "link", "set", self.dev_gs, "up" if up else "down")

    def start(self, ns: str, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "ab")
        p = subprocess.Popen(
            ["ip", "netns", "exec", ns, *argv],
            cwd=ROOT,
            stdout=subprocess.PIPE if name == "probe" else log,
            stderr=log,
            start_new_session=True,
            text=name == "probe",
            env=self.env,
        )
        log.close()
        self.procs.append(p)
        return p

    def listening(self, ns: str, ip: str, port: int) -> bool:
        """Does something accept TCP connections on ip:port, seen from inside namespace ns?"""
        probe = "import socket, sys; socket.create_connection((sys.argv[1], int(sys.argv[2])), 0.5)"
        r = subprocess.run(
            ["ip", "netns", "exec", ns, PY, "-c", probe, ip, str(port)],
            capture_output=True,
            timeout=10,
        )
        return r.returncode == 0

    def log(self, name: str) -> str:
        try:
            return (self.tmp / f"{name}.log").read_text(errors="replace")[-4000:]
        except OSError:
            return ""

    def close(self) -> None:
        for p in self.procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        try:
            for p in self.procs:
                p.wait(timeout=10)
        finally:
            for ns in (self.gs, self.air):
                subprocess.run(["ip", "netns", "del", ns], capture_output=True)


@pytest.fixture
def hosts(tmp_path):
    import io

    from arena.launcher import compile_kernels

    compile_kernels(io.StringIO())  # once, before the processes race to do it
    h = Hosts(tmp_path)
    try:
        h.up()
        yield h
    finally:
        h.close()


class Probe:
    """Reads the probe's JSON lines in a thread; keeps every sample per vehicle."""

    def __init__(self, proc: subprocess.Popen):
        import threading

        self.samples: dict[str, list[dict]] = {}
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self.thread.start()

    def _read(self, proc):
        for line in proc.stdout:
            d = json.loads(line)
            with self.lock:
                self.samples.setdefault(d["id"], []).append(d)

    def latest(self) -> dict[str, dict]:
        with self.lock:
            return {k: v[-1] for k, v in self.samples.items()}

    def wait(self, cond, timeout: float, what: str) -> dict[str, dict]:
        """The latest sample of every vehicle, once cond holds on them."""
        return wait_for(
            lambda: (lat := self.latest()) and cond(lat) and lat, timeout, what, 0.05, self.latest
        )

    def to_monotonic(self, vid: str, t_vehicle: float) -> float:
        """Vehicle clock -> CLOCK_MONOTONIC: the smallest (receive - send) offset seen."""
        with self.lock:
            off = min(s["rx"] - s["t"] for s in self.samples[vid])
        return t_vehicle + off


def _start_fleet(h: Hosts, n: int, port: int) -> Probe:
    gs_ep = f"tcp/{h.ip_gs}:{port}"
    air_ep = f"tcp/127.0.0.1:{port + 1}"
    h.start(h.gs, "router_gs", [*ARENA, "router", "--listen", gs_ep])
    wait_for(
        lambda: h.listening(h.gs, h.ip_gs, port),
        30.0,
        "the ground router listening",
        details=lambda: h.log("router_gs"),
    )
    # one router per host, linked as a user would link them (arena router --connect)
    h.start(h.air, "router_air", [*ARENA, "router", "--listen", air_ep, "--connect", gs_ep])
    wait_for(
        lambda: h.listening(h.air, "127.0.0.1", port + 1),
        30.0,
        "the air router listening",
        details=lambda: h.log("router_air"),
    )
    common = ["--arena", "fma"]
    # the ground station reaches its router through the namespace's own address on the veth side
    h.start(h.gs, "mocap", [*ARENA, "mocap", "--connect", gs_ep, *common])
    h.start(
        h.gs, "offboard", [*ARENA, "offboard", "--connect", gs_ep, "--mission", "hover", *common]
    )
    h.start(h.air, "vehicles", [*ARENA, "vehicle", "--id", "v01", "--count", str(n),
                                "--connect", air_ep, *common])  # fmt: skip
    return Probe(h.start(h.air, "probe", [PY, "-c", PROBE, air_ep]))


def _flying(n):
    return lambda lat: (
        len(lat) == n and all(s["phase"] == "offboard" and s["z"] > 0.7 for s in lat.values())
    )


def _first_transition(samples: list[dict], dst: str, after_vehicle_t: float):
    for s in samples:
        for t, _src, d, reason in s["tr"]:
            if d == dst and t >= after_vehicle_t:
                return t, reason
    return None


def test_veth_cut_sends_every_far_vehicle_into_the_failsafe_and_back(hosts, tmp_path):
    n = 3
    probe = _start_fleet(hosts, n, 17900 + os.getpid() % 500)
    flying = probe.wait(_flying(n), 60.0, "the fleet flying under offboard control")
    probe.wait(  # 1 s of hover on the vehicles' own clocks before the cut
        lambda lat: all(lat[v]["t"] >= flying[v]["t"] + 1.0 for v in flying),
        30.0,
        "1 s of hover before the cut",
    )

    # --- cut: every vehicle enters emergency within 100 ms of the cut
    t_cut = time.monotonic()
    hosts.link(False)
    probe.wait(
        lambda lat: all(s["phase"] == "emergency_hover" for s in lat.values()),
        5.0,
        "every vehicle in emergency hover",
    )
    for vid, samples in probe.samples.items():
        vt_cut = t_cut - probe.to_monotonic(vid, 0.0)  # the cut on this vehicle's clock
        got = _first_transition(samples, "emergency_hover", vt_cut - 0.02)
        assert got is not None, (vid, samples[-1])
        t_em, reason = got
        assert reason == "command_timeout", (vid, reason)
        assert probe.to_monotonic(vid, t_em) - t_cut < 0.100, (vid, t_em, vt_cut)

    # --- restore before the crash landing ends (2 s hover + ~1.4 s landing from 1 m); the sleep is
    # the length of the radio failure under test
    time.sleep(0.8)
    hosts.link(True)
    lat = probe.wait(
        lambda lat: all(s["phase"] == "offboard" for s in lat.values()),
        10.0,
        "every vehicle back under offboard control",
    )
    for vid, samples in probe.samples.items():
        vt_cut = t_cut - probe.to_monotonic(vid, 0.0)
        since = {(t, d, r) for s in samples for t, _, d, r in s["tr"] if t >= vt_cut - 0.02}
        assert any(d == "offboard" and r == "cause_cleared" for _, d, r in since), (vid, since)
        assert not any(d in ("idle", "motors_off") for _, d, _ in since), (vid, since)
    heights = {v: (s["t"], s["z"], s["phase"], s["tr"][-4:]) for v, s in lat.items()}
    assert all(s["z"] > 0.2 for s in lat.values()), heights  # caught in the air, not on the floor

    # --- cut for good: they land and go idle on the floor
    probe.wait(_flying(n), 30.0, "the fleet flying again")
    hosts.link(False)
    probe.wait(
        lambda lat: all(s["phase"] == "idle" and s["z"] < 0.05 for s in lat.values()),
        15.0,
        "every vehicle idle on the floor",
    )
