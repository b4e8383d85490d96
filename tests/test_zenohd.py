"""The live fleet through the stock Zenoh router, zenohd, of the same version as eclipse-zenoh:
the configuration `arena credentials --zenohd` writes (users, access control) is all it gets.

The binary comes from docker/zenohd.sh (cargo install, cached outside the repository); where it
has not been built, the test is skipped with that reason.
"""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
from pathlib import Path

import pytest
import zenoh
from live_helpers import ARENA, ROOT, LiveArena, wait_port

from channels import session as zs

VERSION = importlib.metadata.version("eclipse-zenoh")
CACHE = Path(os.environ.get("ARENA_CACHE", "/var/cache/zenoh-arena"))
ZENOHD = Path(os.environ.get("ARENA_ZENOHD") or CACHE / f"zenohd-{VERSION}" / "bin" / "zenohd")

pytestmark = [
    pytest.mark.live,
    pytest.mark.skipif(
        not os.access(ZENOHD, os.X_OK),
        reason=f"no stock zenohd {VERSION} at {ZENOHD}: build it with docker/zenohd.sh",
    ),
]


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
