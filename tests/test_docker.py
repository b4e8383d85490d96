"""The docker-compose demo on a real Docker engine: `docker/compose.yaml` with twelve vehicle
replicas, built by docker/images.sh (no registry needed), watched by the test as an observer.

twelve distinct ids (v01..v12 from the replica numbers) fly under offboard control within
UP_LIMIT s of `up`; the dashboard answers on its loopback port; `arena status` and `arena inject`
work through `docker compose exec` with no options.

What the fleet does when Docker kills or a service crashes is tests/test_docker_faults.py.

Marked ``docker``; skipped, with the reason, where no Docker engine answers. Every container,
network and volume of the project goes at the end, also when a test fails.
"""

from __future__ import annotations

import json
import secrets
import time
import urllib.request

import pytest
from docker_helpers import MARKS, Project, build_images

pytestmark = MARKS

N = 12
IDS = [f"v{i:02d}" for i in range(1, N + 1)]
UP_LIMIT = 120.0  # s from `up` to all twelve in offboard flight (measured: docs/live.md#docker)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    build_images()
    p = Project(f"arena-test-{secrets.token_hex(3)}", tmp_path_factory.mktemp("compose"))
    try:
        t0 = time.monotonic()
        p.compose("up", "-d", "--scale", f"vehicle={N}")
        p.observe()
        p.wait(lambda: p.flying(IDS), UP_LIMIT, f"{IDS} in offboard flight")
        p.t_up = time.monotonic() - t0
        print(f"compose up -> all {N} in offboard flight: {p.t_up:.1f} s")
        yield p
    finally:
        p.down()


def test_twelve_replicas_fly_with_distinct_ids_and_the_tools_work_inside(demo):
    assert sorted(demo.tel) == IDS and demo.t_up <= UP_LIMIT
    port = demo.env["ARENA_DASHBOARD_PORT"]
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
        assert r.status == 200
    st = demo.exec("offboard", "arena", "status", "--json")
    assert st.returncode == 0, st.stderr
    rows = json.loads(st.stdout)
    assert [r["id"] for r in rows] == IDS
    assert all(r["owner"] == "ground" for r in rows), rows
    assert {r["phase"] for r in rows} <= {"offboard", "emergency_hover"}, (
        rows
    )  # docker_helpers.STUMBLES
    since = demo.clock("v03")
    inj = demo.exec("offboard", "arena", "inject", "occlusion", "v03", "--for", "1")
    assert inj.returncode == 0 and "occlusion v03 for 1 s" in inj.stdout, inj.stderr
    demo.wait(lambda: demo.entered("v03", "emergency_hover", since), 10, "v03 in the fail-safe")
    demo.wait(lambda: demo.flying(["v03"]), 60, "v03 back under offboard control")
