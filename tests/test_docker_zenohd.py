"""The compose demo with the stock Zenoh router: docker/compose.zenohd.yaml over compose.yaml, the
router an image of the zenohd docker/zenohd.sh built (docker/images.sh zenohd; the official
eclipse/zenoh image where a registry is reachable), reading the configuration the credentials
service writes. Two vehicles fly; `arena status` and `arena inject` work through it.

Marked ``docker``; skipped, with the reason, where no Docker engine answers or zenohd has not been
built.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess

import pytest
from docker_helpers import DOCKER, MARKS, ROOT, VERSION, ZENOHD, Project, build_images

pytestmark = [
    *MARKS,
    pytest.mark.skipif(
        not os.access(ZENOHD, os.X_OK),
        reason=f"no stock zenohd {VERSION} at {ZENOHD}: build it with docker/zenohd.sh",
    ),
]
IMAGE = f"zenoh-arena-zenohd:{VERSION}"


def test_the_compose_fleet_flies_through_the_stock_router(tmp_path):
    build_images()
    made = subprocess.run([str(DOCKER / "images.sh"), "zenohd"], cwd=ROOT, capture_output=True,
                          text=True)  # fmt: skip
    assert made.returncode == 0, made.stderr
    p = Project(
        f"arena-test-z{secrets.token_hex(3)}",
        tmp_path,
        files=("compose.yaml", "compose.zenohd.yaml"),
        env={"ARENA_ZENOHD_IMAGE": IMAGE},
    )
    try:
        p.compose("up", "-d", "--scale", "vehicle=2")
        router = p.container("router")
        assert p.inspect(router, "{{.Config.Image}}") == IMAGE
        p.observe()
        p.wait(lambda: p.flying(["v01", "v02"]), 120, "v01 and v02 flying via zenohd")
        st = p.exec("offboard", "arena", "status", "--json")
        assert st.returncode == 0, st.stderr
        assert [r["owner"] for r in json.loads(st.stdout)] == ["ground", "ground"], st.stdout
        since = p.clock("v02")
        inj = p.exec("offboard", "arena", "inject", "occlusion", "v02", "--for", "1")
        assert inj.returncode == 0, inj.stderr
        p.wait(lambda: p.entered("v02", "emergency_hover", since), 10, "v02 in the fail-safe")
        p.wait(lambda: p.flying(["v02"]), 60, "v02 back under offboard control")
    finally:
        p.down()
