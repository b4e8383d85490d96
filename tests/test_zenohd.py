"""The arena with Zenoh software that is not ours: the live fleet through the stock Zenoh router
(zenohd, of the same version as eclipse-zenoh, given only the configuration `arena credentials
--zenohd` writes), and a Rust client reading the vehicles' telemetry from the documented keys.

The binaries come from docker/zenohd.sh and docker/rust-listener.sh (cargo, cached outside the
repository); a test whose binary has not been built is skipped with that reason.
"""

from __future__ import annotations

import os
import re
import subprocess

import pytest
import zenoh
from docker_helpers import CACHE, VERSION, ZENOHD
from live_helpers import ARENA, ROOT, LiveArena, wait_port

from channels import session as zs

LISTENER = CACHE / "rust-listener-target" / "release" / "arena-listener"

pytestmark = pytest.mark.live


@pytest.mark.skipif(
    not os.access(ZENOHD, os.X_OK),
    reason=f"no stock zenohd {VERSION} at {ZENOHD}: build it with docker/zenohd.sh",
)
def test_the_fleet_flies_through_the_stock_router_with_its_access_control(tmp_path):
    arena = LiveArena(tmp_path)
    try:
        made = subprocess.run(
            [*ARENA, "credentials", "--zenohd", arena.endpoint, "--state-dir", str(arena.state)],
            cwd=ROOT, capture_output=True, text=True, check=True,
        )  # fmt: skip
        config = arena.state / "zenohd.json5"
        assert str(config) in made.stdout
        log = open(tmp_path / "router.log", "ab")
        arena.procs["router"] = subprocess.Popen(
            [str(ZENOHD), "-c", str(config)],
            stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
        log.close()
        assert wait_port("127.0.0.1", arena.port, 15.0), arena.log("router")
        arena.start("mocap", "mocap")
        arena.start("offboard", "offboard", "--mission", "hover")
        ids = ["v01", "v02"]
        for vid in ids:
            arena.start(vid, "vehicle", "--id", vid)
        arena.observe()
        arena.wait(lambda: arena.all_flying(ids), 120.0, "both vehicles flying via zenohd")
        # the tools, through the stock router
        st = subprocess.run([*ARENA, "status", "--connect", arena.endpoint], cwd=ROOT,
                            env=arena.env, capture_output=True, text=True, timeout=60)  # fmt: skip
        assert st.returncode == 0 and st.stdout.count("ground#1") == 2, st.stdout + st.stderr
        since = arena.clock("v01")
        inj = subprocess.run(
            [*ARENA, "inject", "occlusion", "v01", "--for", "1", "--connect", arena.endpoint],
            cwd=ROOT, env=arena.env, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert inj.returncode == 0, inj.stderr
        arena.wait(lambda: arena.entered("v01", "emergency_hover", since), 10.0, "occluded")
        arena.wait(lambda: arena.all_flying(ids), 60.0, "v01 back under offboard control")
        # zenohd enforces the arena's users: no credential, no session
        with pytest.raises(zenoh.ZError):
            zs.open_session(connect=[arena.endpoint], timeout_ms=2000).close()
    finally:
        arena.close()


@pytest.mark.skipif(
    not os.access(LISTENER, os.X_OK),
    reason=f"no Rust listener at {LISTENER}: build it with docker/rust-listener.sh",
)
def test_a_rust_client_reads_the_telemetry_from_the_documented_keys(tmp_path):
    arena = LiveArena(tmp_path)
    try:
        ids = arena.start_fleet(1, "hover")
        arena.wait(lambda: arena.all_flying(ids), 120.0, "v01 flying")
        cred = arena.credential("observer")
        out = subprocess.run(
            [str(LISTENER), arena.endpoint, arena.arena, cred.user, cred.password, "20"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr
        lines = out.stdout.splitlines()
        assert len(lines) == 20, out.stdout
        for line in lines:
            m = re.fullmatch(
                r"arena/fma/vehicle/v01/telemetry id=v01 phase=(\w+) z=([-\d.]+)", line
            )
            assert m and m.group(1) == "offboard" and float(m.group(2)) > 0.7, line
        # without a credential the router admits no one, Rust clients included
        bad = subprocess.run(
            [str(LISTENER), arena.endpoint, arena.arena, cred.user, "wrong", "1"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert bad.returncode != 0 and not bad.stdout
    finally:
        arena.close()
