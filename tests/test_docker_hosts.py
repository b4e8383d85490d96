"""Two hosts as two compose projects on a real Docker engine: the ground station's
(docker/compose.yaml, one vehicle) and a vehicles-only host (docker/compose.vehicles.yaml, two
replicas with ARENA_ID_OFFSET=16, a copy of the ground's state directory), whose router links to
the ground's router. The vehicles host's router is attached to the ground project's network, as
a second machine on the same LAN would be.

1. the two-host files give distinct ids: v01 on the ground host, v17 and v18 on the other, all
   three flying under the one ground station;
2. a partition (`docker network disconnect` of the vehicles host's router): v17 and v18 lose their
   commands and enter the fail-safe on the command timeout; the link is back (`docker network
   connect`) before the crash landing ends, and both are back under offboard control in the air.

Marked ``docker``; skipped, with the reason, where no Docker engine answers.
"""

from __future__ import annotations

import secrets
import subprocess
import time

import pytest
from docker_helpers import MARKS, Project, build_images

pytestmark = MARKS

AIR = ["v17", "v18"]


@pytest.fixture
def hosts(tmp_path):
    build_images()
    tag = secrets.token_hex(3)
    ground = Project(f"arena-test-g{tag}", tmp_path)
    air = None
    try:
        ground.compose("up", "-d", "--scale", "vehicle=1")
        ground.observe()
        ground.wait(lambda: ground.flying(["v01"]), 120, "v01 flying on the ground host")
        router = ground.container("router")
        net = f"{ground.name}_default"
        ip = ground.inspect(router, f'{{{{(index .NetworkSettings.Networks "{net}").IPAddress}}}}')
        air = Project(
            f"arena-test-a{tag}",
            tmp_path,
            files=("compose.vehicles.yaml",),
            env={"GROUND_HOST": ip, "ARENA_STATE_DIR": str(ground.state_dir())},
            publish=False,
        )
        air.compose("up", "-d", "--scale", "vehicle=2")
        air.net = net
        air.router = air.container("router")
        subprocess.run(["docker", "network", "connect", net, air.router], check=True)
        yield ground, air
    finally:
        if air is not None:
            try:
                subprocess.run(["docker", "network", "disconnect", "-f", net, air.router],
                               capture_output=True)  # fmt: skip
            except Exception:
                pass
            air.down()
        ground.down()


def test_two_hosts_distinct_ids_and_a_partition_healed_in_the_air(hosts):
    ground, air = hosts
    ground.wait(lambda: ground.flying(["v01", *AIR]), 120, "v01, v17 and v18 flying")
    assert sorted(ground.tel) == ["v01", *AIR]
    since = {v: ground.clock(v) for v in AIR}
    t0 = time.monotonic()
    subprocess.run(["docker", "network", "disconnect", air.net, air.router], check=True)
    while time.monotonic() - t0 < 1.0:  # one second cut off: the fail-safe hovers
        time.sleep(0.05)
    subprocess.run(["docker", "network", "connect", air.net, air.router], check=True)
    ground.wait(
        lambda: (
            all(ground.entered(v, "emergency_hover", since[v]) for v in AIR) and ground.flying(AIR)
        ),
        60,
        "v17 and v18 back under offboard control after the partition",
    )
    for v in AIR:
        entry = ground.entered(v, "emergency_hover", since[v])[0]
        assert entry.reason == "command_timeout", (v, entry)
        landed = ground.entered(v, "crash_landing", since[v]) + ground.entered(v, "idle", since[v])
        assert not landed, (v, landed)  # back in the air, before the crash landing ended
    assert ground.flying(["v01"])
