"""docker/Dockerfile and the compose files, checked without a Docker engine.

The compose files are parsed with PyYAML (``yaml.safe_load``). Every service command that runs
`arena` must parse as a real `arena` subcommand, after the ``${VAR...}`` interpolation compose
applies (:func:`interpolate`).

- compose.yaml: the ground station and a scalable vehicle service;
- compose.zenohd.yaml: override, the stock eclipse/zenoh router in place of ours;
- compose.ground.yaml: override, the router's 7447 published for a second host;
- compose.vehicles.yaml: a second host, its own router linked to ${GROUND_HOST} and vehicles.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from arena.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "docker" / "compose.yaml"
ZENOHD = ROOT / "docker" / "compose.zenohd.yaml"
GROUND = ROOT / "docker" / "compose.ground.yaml"
VEHICLES = ROOT / "docker" / "compose.vehicles.yaml"
DOCKERFILE = ROOT / "docker" / "Dockerfile"

# Every flag of zenohd 1.x (zenohd/src/main.rs, struct Args), long and short.
ZENOHD_FLAGS = {
    "-c", "--config", "-l", "--listen", "-e", "--connect", "-i", "--id", "-P", "--plugin",
    "--plugin-search-dir", "--no-timestamp", "--no-multicast-scouting", "--rest-http-port",
    "--cfg", "--adminspace-permissions",
}  # fmt: skip


def load_compose(path: Path = COMPOSE) -> dict:
    doc = yaml.safe_load(path.read_text())
    assert isinstance(doc, dict), f"{path.name}: not a YAML mapping"
    return doc


_VAR = re.compile(r"\$\{(\w+)(?:(:?[-?])([^}]*))?\}")


def interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``, ``${VAR:?error}`` and
    ``${VAR?error}`` (the colon forms treat an empty value as unset); a missing required variable
    raises ``KeyError`` with its error text, as compose refuses to start."""

    def sub(m: re.Match) -> str:
        name, op, arg = m.group(1), m.group(2) or "", m.group(3) or ""
        value = env.get(name)
        unset = value is None or (op.startswith(":") and value == "")
        if op.endswith("?") and unset:
            raise KeyError(f"{name}: {arg}")
        if op.endswith("-") and unset:
            return arg
        return value or ""

    return _VAR.sub(sub, text)


def arena_args(name: str, cmd: list[str], env: dict[str, str] | None = None):
    """The parsed `arena` command of service ``name`` (interpolated with ``env``), or None when the
    dashboard module, not installed in this checkout, is what it runs."""
    assert isinstance(cmd, list) and cmd[0] == "arena", (name, cmd)
    argv = [interpolate(a, env or {}) for a in cmd[1:]]
    parser = build_parser()
    if argv[0] not in parser._subparsers._group_actions[0].choices:  # noqa: SLF001
        assert argv[0] == "dashboard", f"{name}: {argv[0]!r} is not an arena subcommand"
        return None
    args = parser.parse_args(argv)
    assert callable(args.func)
    return args


def builders(services: dict) -> list[str]:
    return [n for n, svc in services.items() if "build" in svc]


def test_interpolate_like_compose():
    env = {"A": "10.0.0.5", "E": ""}
    assert interpolate("tcp/${A:?no A}:7447", env) == "tcp/10.0.0.5:7447"
    assert interpolate("${B:-16}/${E:-x}/${E-x}/${A:-x}", env) == "16/x//10.0.0.5"
    assert interpolate("${B}", env) == ""
    for bad in ("${B:?set B}", "${E:?set E}", "${B?set B}"):
        with pytest.raises(KeyError, match="set"):
            interpolate(bad, env)
    assert interpolate("${E?x}", env) == ""


def test_compose_services_and_commands_are_real_arena_subcommands():
    doc = load_compose()
    services = doc["services"]
    assert {"router", "mocap", "offboard", "dashboard", "vehicle"} <= set(services)
    for name in ("router", "mocap", "offboard", "vehicle"):  # real time, or the fleet stumbles
        assert "SYS_NICE" in services[name].get("cap_add", []), name
    for name, svc in services.items():
        args = arena_args(name, svc["command"])
        if args is not None and name not in ("router", "credentials"):
            assert args.connect == "tcp/router:7447", name
            assert not args.insecure, name
    # secure: every role finds its credential in the state volume the one-shot service fills
    for name, svc in services.items():
        assert svc["environment"]["ARENA_STATE_DIR"] == "/state", name
        assert "state:/state" in svc["volumes"], name
    assert arena_args("credentials", services["credentials"]["command"]).zenohd
    after = services["router"]["depends_on"]["credentials"]["condition"]
    assert after == "service_completed_successfully"
    assert "state" in doc["volumes"]
    # one image for every role, built once, by a service that is ours in every variant (an
    # override swapping the router's image must not inherit a build section)
    images = {svc.get("image") for svc in services.values()}
    assert images == {"zenoh-arena:latest"}
    assert builders(services) == ["mocap"]
    assert services["mocap"]["build"]["dockerfile"] == "docker/Dockerfile"
    # only the dashboard is published, on loopback; a second host needs compose.ground.yaml
    published = {n: svc["ports"] for n, svc in services.items() if "ports" in svc}
    assert list(published) == ["dashboard"]
    assert [interpolate(p, {}) for p in published["dashboard"]] == ["127.0.0.1:8080:8080"]
    assert "ARENA_ID_OFFSET" not in services["vehicle"]["environment"]  # replicas: v01, v02, ...


def test_vehicle_replicas_get_distinct_ids_without_editing():
    from channels.identity import auto_id

    svc = load_compose()["services"]["vehicle"]
    args = build_parser().parse_args(svc["command"][1:])
    assert args.id == "auto"
    assert "hostname" not in svc and "container_name" not in svc  # would break --scale
    # what `--id auto` derives from replica names and from bare container ids
    names = [f"zenoh-arena-vehicle-{n}" for n in range(1, 13)]
    ids = [auto_id(h, resolve=False) for h in names]
    assert ids == [f"v{n:02d}" for n in range(1, 13)]
    cids = ["3f2a9b1c0d4e", "a81c0f9e22b7"]
    assert len({auto_id(h, resolve=False) for h in cids}) == 2


def test_auto_id_offset(monkeypatch):
    from channels import identity

    replica = "zenoh-arena-air-vehicle-3"
    monkeypatch.delenv(identity.ID_OFFSET_ENV, raising=False)
    assert identity.auto_id(replica, resolve=False) == "v03"
    assert identity.auto_id(replica, resolve=False, offset=16) == "v19"
    monkeypatch.setenv(identity.ID_OFFSET_ENV, "16")
    assert identity.auto_id(replica, resolve=False) == "v19"
    assert identity.auto_id(replica, resolve=False, offset=0) == "v03"  # the argument wins
    # the PTR path (compose's DNS names the replica) takes the offset too
    monkeypatch.setattr(
        identity, "replica_name", lambda host: f"{replica}.zenoh-arena-air_default."
    )
    assert identity.auto_id("3f2a9b1c0d4e") == "v19"
    # a name without a replica number is unique already: no offset
    monkeypatch.setattr(identity, "replica_name", lambda host: "")
    assert identity.auto_id("3f2a9b1c0d4e") == "3f2a9b1c0d4e"
    for bad in ("-1", "x", "1.5", "10000"):
        monkeypatch.setenv(identity.ID_OFFSET_ENV, bad)
        with pytest.raises(ValueError, match=identity.ID_OFFSET_ENV):
            identity.auto_id(replica, resolve=False)
    monkeypatch.setenv(identity.ID_OFFSET_ENV, "")
    assert identity.auto_id(replica, resolve=False) == "v03"


def test_a_bad_id_offset_is_one_line_from_the_cli(monkeypatch, capsys):
    from arena import cli
    from channels import identity

    monkeypatch.setenv(identity.ID_OFFSET_ENV, "x")
    assert cli.main(["vehicle", "--id", "auto", "--connect", "tcp/127.0.0.1:9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and identity.ID_OFFSET_ENV in err[0], err


def test_zenohd_override_runs_the_stock_router_of_our_zenoh_version():
    from importlib.metadata import version

    base = load_compose()["services"]
    over = load_compose(ZENOHD)["services"]
    assert set(over) == {"router"}  # nothing else changes
    router = {**base["router"], **over["router"]}  # compose's merge for these keys
    assert interpolate(router["image"], {}) == f"eclipse/zenoh:{version('eclipse-zenoh')}"
    assert "build" not in router  # else compose would build our Dockerfile under zenohd's tag
    cmd = router["command"]  # arguments to the image's entrypoint, /zenohd
    assert cmd[0] != "arena" and "zenohd" not in cmd[0]
    flags = [a for a in cmd if a.startswith("-")]
    assert set(flags) <= ZENOHD_FLAGS, set(flags) - ZENOHD_FLAGS
    assert "--no-multicast-scouting" in flags
    listen = [cmd[i + 1] for i, a in enumerate(cmd) if a in ("-l", "--listen")]
    assert listen and set(listen) <= {"tcp/0.0.0.0:7447", "tcp/[::]:7447"}, listen
    assert not any(a in ("-e", "--connect") for a in cmd)
    # secure as ours: the configuration the credentials service writes, in the state volume
    conf = cmd[cmd.index("-c") + 1]
    credentials = arena_args("credentials", base["credentials"]["command"])
    assert conf == "/state/zenohd.json5" and credentials.zenohd == "tcp/0.0.0.0:7447"
    # the clients' endpoint is the service name and the port zenohd listens on
    for name, svc in base.items():
        args = arena_args(name, svc["command"])
        if args is not None and name not in ("router", "credentials"):
            assert args.connect == "tcp/router:7447", name


def test_ground_override_publishes_the_router_port():
    base = load_compose()["services"]
    over = load_compose(GROUND)["services"]
    assert set(over) == {"router"} and set(over["router"]) == {"ports"}
    assert over["router"]["ports"] == ["7447:7447"]
    assert "ports" not in base["router"]
    # the vehicles host links to the port published here
    vr = arena_args(
        "router", load_compose(VEHICLES)["services"]["router"]["command"], {"GROUND_HOST": "g"}
    )
    assert vr.connect == ["tcp/g:7447"]


def test_vehicles_host_links_its_router_to_the_ground_host():
    doc = load_compose(VEHICLES)
    services = doc["services"]
    assert set(services) == {"router", "vehicle"}
    assert {svc.get("image") for svc in services.values()} == {"zenoh-arena:latest"}
    assert builders(services) == ["vehicle"]
    assert services["vehicle"]["build"]["dockerfile"] == "docker/Dockerfile"
    assert not any("ports" in svc for svc in services.values())
    cmd = services["router"]["command"]
    with pytest.raises(KeyError, match="GROUND_HOST"):
        arena_args("router", cmd, {})  # compose refuses to start without GROUND_HOST
    args = arena_args("router", cmd, {"GROUND_HOST": "10.0.0.5"})
    assert args.func.__name__ == "cmd_router"
    assert args.listen == ["tcp/0.0.0.0:7447"]
    assert args.connect == ["tcp/10.0.0.5:7447"]
    veh = services["vehicle"]
    args = arena_args("vehicle", veh["command"], {})
    assert args.func.__name__ == "cmd_vehicle"
    assert args.id == "auto" and args.count == 1
    assert args.connect == "tcp/router:7447"
    assert "hostname" not in veh and "container_name" not in veh  # would break --scale
    assert veh["depends_on"] == ["router"]


def test_two_hosts_of_twelve_get_distinct_ids_and_pads(monkeypatch):
    """Both hosts' replicas are numbered 1..12; the vehicles host's offset keeps ids and spawn pads
    apart."""
    from arena import pads
    from channels import identity

    env = load_compose(VEHICLES)["services"]["vehicle"]["environment"]
    offset = interpolate(env[identity.ID_OFFSET_ENV], {})
    assert interpolate(env[identity.ID_OFFSET_ENV], {identity.ID_OFFSET_ENV: "32"}) == "32"
    monkeypatch.delenv(identity.ID_OFFSET_ENV, raising=False)
    ground = [identity.auto_id(f"zenoh-arena-vehicle-{n}", resolve=False) for n in range(1, 13)]
    monkeypatch.setenv(identity.ID_OFFSET_ENV, offset)
    air = [identity.auto_id(f"zenoh-arena-air-vehicle-{n}", resolve=False) for n in range(1, 13)]
    assert ground == [f"v{n:02d}" for n in range(1, 13)]
    assert len(set(ground + air)) == 24, air
    assert len({pads.spawn_position(v) for v in ground + air}) == 24


def _us(text: str) -> float:
    """A compose duration ("450us", "10ms") in microseconds."""
    m = re.fullmatch(r"(\d+)(us|ms)", str(text))
    assert m, f"not a duration in us or ms: {text!r}"
    return int(m.group(1)) * (1000 if m.group(2) == "ms" else 1)


@pytest.mark.parametrize(
    "base, over, fleet",
    [("compose.yaml", "compose.realtime.yaml", 12), ("compose.vehicles.yaml",
      "compose.vehicles.realtime.yaml", 12)],
)  # fmt: skip
def test_realtime_overrides_fit_the_budget_realtime_sh_gives(base, over, fleet):
    """Each real-time service of the base file has a share; the twelve-vehicle demo's shares add
    up to no more than docker/realtime.sh's default budget (the kernel refuses a container past
    it); a share is under its 10 ms period."""
    services = load_compose(ROOT / "docker" / base)["services"]
    shares = load_compose(ROOT / "docker" / over)["services"]
    rt = {n for n, s in services.items() if "SYS_NICE" in s.get("cap_add", [])}
    assert set(shares) == rt, (set(shares), rt)
    m = re.search(r"RUNTIME=\$\{1:-(\d+)\}", (ROOT / "docker" / "realtime.sh").read_text())
    budget = int(m.group(1)) / 1e6
    ratio = {n: _us(s["cpu_rt_runtime"]) / _us(s["cpu_rt_period"]) for n, s in shares.items()}
    assert all(0 < r < 1 for r in ratio.values()), ratio
    total = sum(r * (fleet if n == "vehicle" else 1) for n, r in ratio.items())
    assert total <= budget + 1e-9, (total, budget)


def test_dockerfile_builds_on_any_base_python_slim_by_default():
    text = DOCKERFILE.read_text()
    assert re.search(r"^ARG BASE=python:3\.11-slim$", text, re.M)
    assert re.findall(r"^FROM (\S+)", text, re.M) == ["${BASE}", "${BASE}"]
    assert "arena compile" in text  # the kernels are baked into the image


@pytest.mark.parametrize(
    "role", ["router", "vehicle", "mocap", "offboard", "inject", "status", "up"]
)
def test_live_subcommands_registered(role):
    parser = build_parser()
    assert role in parser._subparsers._group_actions[0].choices  # noqa: SLF001
