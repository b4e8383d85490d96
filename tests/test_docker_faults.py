"""What the docker-compose fleet does when Docker kills a container or a service crashes, on a
real Docker engine (docker/images.sh builds the images; tests/docker_helpers.py runs the project):

1. a crash of the mocap service, then of the router (their main process SIGKILLed from the host):
   every vehicle enters the fail-safe (mocap lost; the command timeout, 50 ms after its last
   command), and the fleet flies again once `restart: unless-stopped` has started the service
   again;
2. `docker kill` of one vehicle's container: its liveliness token is gone within 1 s (what
   `arena status` and the dashboard show as lost), the others fly on; `up` brings it back and it
   flies again.

Four vehicle replicas: on a host whose containers may not schedule in real time, twelve 800 Hz
containers on two cores leave too little slack for Docker's own work (tests/test_docker.py flies
the twelve). Marked ``docker``; skipped, with the reason, where no Docker engine answers.
"""

from __future__ import annotations

import json
import secrets
import subprocess
import time

import pytest
from docker_helpers import MARKS, Project, build_images

pytestmark = MARKS

N = 4
IDS = [f"v{i:02d}" for i in range(1, N + 1)]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    build_images()
    p = Project(f"arena-test-{secrets.token_hex(3)}", tmp_path_factory.mktemp("compose"))
    try:
        p.compose("up", "-d", "--scale", f"vehicle={N}")
        p.observe()
        p.wait(lambda: p.flying(IDS), 120, f"{IDS} in offboard flight")
        yield p
    finally:
        p.down()


@pytest.mark.parametrize("service, reason", [("mocap", "mocap_lost"), ("router", None)])
def test_a_crashed_service_puts_the_fleet_in_the_fail_safe_and_its_restart_flies_it_again(
    demo, service, reason
):
    demo.wait(demo.settled(IDS), 90, "the fleet flying")
    since = {v: demo.clock(v) for v in IDS}
    restarts = int(demo.inspect(demo.container(service), "{{.RestartCount}}"))
    demo.crash(service)
    demo.wait(
        lambda: int(demo.inspect(demo.container(service), "{{.RestartCount}}")) > restarts,
        30,
        f"Docker restarting {service}",
    )
    # mocap gone, the ground station flags it in its commands; the router gone, no command
    # arrives and the firmware's timeout fires 50 ms after the last one (a stumble may come
    # first, with either reason: docker_helpers.STUMBLES)
    why = reason or "command_timeout"

    def entered_for_it(v: str) -> bool:
        return any(x.reason == why for x in demo.entered(v, "emergency_hover", since[v]))

    demo.wait(
        lambda: all(entered_for_it(v) for v in IDS),
        60,
        f"every vehicle's {why}",
        lambda: {v: demo.tel[v].transitions for v in IDS},
    )
    demo.wait(demo.settled(IDS), 120, f"the fleet flying again after the {service}")


def test_a_killed_vehicle_container_is_lost_at_once_and_up_brings_it_back(demo):
    others = [v for v in IDS if v != "v03"]
    since = {v: demo.clock(v) for v in others}
    cid = demo.container("vehicle", 3)
    t_kill = time.monotonic()
    subprocess.run(["docker", "kill", cid], check=True, capture_output=True)
    demo.wait(lambda: "v03" not in demo.alive, 10, "v03's token gone")
    assert demo.gone["v03"] - t_kill <= 1.0, demo.gone["v03"] - t_kill
    st = demo.exec("offboard", "arena", "status", "--json")
    assert "v03" not in [r["id"] for r in json.loads(st.stdout)], st.stdout
    demo.wait(lambda: demo.flying(others), 10, "the others in offboard flight")
    landed = {
        v: demo.entered(v, "emergency_landing", since[v]) + demo.entered(v, "motors_off", since[v])
        for v in others
    }
    assert not any(landed.values()), landed  # no more than a stumble (docker_helpers.STUMBLES)
    stumbles = sum(len(demo.entered(v, "emergency_hover", since[v])) for v in others)
    print(f"v03 lost {demo.gone['v03'] - t_kill:.2f} s after docker kill; {stumbles} stumbles")
    demo.compose("up", "-d", "--no-recreate", "--scale", f"vehicle={N}")  # the others run on
    demo.wait(lambda: "v03" in demo.alive and demo.flying(["v03"]), 90, "v03 flying again")
