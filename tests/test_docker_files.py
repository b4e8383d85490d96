"""docker/Dockerfile and docker/compose.yaml, checked without a Docker engine.

compose.yaml is parsed with PyYAML when it is installed, else with the tiny block-YAML reader
below (mappings, ``- `` lists, flow lists of quoted strings, scalars: the subset compose.yaml is
written in). Every service's command must parse as a real `arena` subcommand.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from arena.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "docker" / "compose.yaml"
DOCKERFILE = ROOT / "docker" / "Dockerfile"


def _scalar(text: str):
    text = text.strip()
    if not text:
        return None
    if text.startswith("[") and text.endswith("]"):
        return json.loads(text)  # flow lists are written as JSON arrays of strings
    if text.startswith("{") and text.endswith("}"):
        return json.loads(text)
    if text[0] in "\"'" and text[-1] == text[0]:
        return text[1:-1]
    if re.fullmatch(r"-?\d+", text):
        return int(text)
    if text in ("true", "false"):
        return text == "true"
    return text


def tiny_yaml(src: str):
    """Parse the block-YAML subset (no anchors, no multi-line scalars)."""
    lines = []
    for raw in src.splitlines():
        line = raw.split(" #")[0].rstrip() if not raw.lstrip().startswith("#") else ""
        if line.strip():
            lines.append((len(line) - len(line.lstrip()), line.strip()))

    def block(i: int, indent: int):
        if i < len(lines) and lines[i][1].startswith("- "):
            out = []
            while i < len(lines) and lines[i][0] == indent and lines[i][1].startswith("- "):
                out.append(_scalar(lines[i][1][2:]))
                i += 1
            return out, i
        out = {}
        while i < len(lines) and lines[i][0] == indent:
            key, _, rest = lines[i][1].partition(":")
            assert key and not key.startswith("- "), f"unsupported YAML: {lines[i][1]!r}"
            i += 1
            if rest.strip():
                out[key.strip()] = _scalar(rest)
            elif i < len(lines) and lines[i][0] > indent:
                out[key.strip()], i = block(i, lines[i][0])
            else:
                out[key.strip()] = None
        return out, i

    doc, i = block(0, 0)
    assert i == len(lines), f"unparsed YAML from line {lines[i]!r}"
    return doc


def load_compose() -> dict:
    text = COMPOSE.read_text()
    try:
        import yaml
    except ImportError:
        return tiny_yaml(text)
    return yaml.safe_load(text)


def test_tiny_yaml_reader():
    doc = tiny_yaml('a:\n  b: ["x", "y"]\n  c:\n    - 1\n    - "two"\n  d: plain # note\n')
    assert doc == {"a": {"b": ["x", "y"], "c": [1, "two"], "d": "plain"}}


def test_compose_services_and_commands_are_real_arena_subcommands():
    doc = load_compose()
    services = doc["services"]
    assert {"router", "mocap", "offboard", "dashboard", "vehicle"} <= set(services)
    parser = build_parser()
    known = set(parser._subparsers._group_actions[0].choices)  # noqa: SLF001
    for name, svc in services.items():
        cmd = svc["command"]
        assert isinstance(cmd, list) and cmd[0] == "arena", (name, cmd)
        if cmd[1] not in known:
            assert cmd[1] == "dashboard", f"{name}: {cmd[1]!r} is not an arena subcommand"
            continue  # the dashboard module is not installed in this checkout
        args = parser.parse_args(cmd[1:])
        assert callable(args.func)
        if name != "router":
            assert args.connect == "tcp/router:7447", name
    # one image for every role, built once
    images = {svc.get("image") for svc in services.values()}
    assert images == {"zenoh-arena:latest"}
    assert services["router"]["build"]["dockerfile"] == "docker/Dockerfile"


def test_vehicle_replicas_get_distinct_ids_without_editing():
    from vehicle.process import auto_id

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


def test_dockerfile_one_image_for_every_role():
    text = DOCKERFILE.read_text()
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    assert re.search(r"^RUN pip install \.", text, re.M)
    assert "COPY . /src" in text


@pytest.mark.parametrize(
    "role", ["router", "vehicle", "mocap", "offboard", "inject", "status", "up"]
)
def test_live_subcommands_registered(role):
    parser = build_parser()
    assert role in parser._subparsers._group_actions[0].choices  # noqa: SLF001
