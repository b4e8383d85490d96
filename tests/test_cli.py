"""What an operator meets on the command line: help texts, `arena status`, `arena up`'s checks."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from arena import cli, commands, launcher
from channels.messages import Telemetry


def _tel(phase: str, reason: str) -> Telemetry:
    return Telemetry(
        seq=1, id="v01", t=1.0, phase=phase, reason=reason, x=0.0, y=0.0, z=1.0, vx=0.0,
        vy=0.0, vz=0.0, phi=0.0, theta=0.0, psi=0.0, cmd_age=0.01, update_age=0.05,
        mocap_ok=True, rejected_cmd=0, rejected_update=0, rejected_decode=0, stale_cmd=0,
        steps=800, late_steps=0,
    )  # fmt: skip


def test_status_shows_a_reason_only_when_it_says_something():
    rows = [
        {"id": "v01", "telemetry": _tel("offboard", "cause_cleared")},
        {"id": "v02", "telemetry": _tel("emergency_hover", "mocap_lost")},
        {"id": "v03", "telemetry": _tel("idle", "calibrating")},
        {"id": "v04", "telemetry": _tel("offboard", "none")},
    ]
    lines = commands.format_status(rows).splitlines()
    cells = {line.split()[0]: line.split()[2] for line in lines[1:]}
    assert cells == {"v01": "-", "v02": "mocap_lost", "v03": "calibrating", "v04": "-"}


def test_every_option_of_arena_up_has_help_and_its_default(capsys):
    with pytest.raises(SystemExit):
        cli.main(["up", "--help"])
    text = " ".join(capsys.readouterr().out.split("options:")[1].split())
    for option, default in (
        ("--vehicles N", "6"),
        ("--router-port PORT", "7447"),
        ("--mission", "circle"),
        ("--speed", "1.0"),
        ("--per-process K", "0"),
        ("--dashboard-port PORT", "8080"),
        ("--duration S", "0.0"),
        ("--arena", "fma"),
    ):
        i = text.index(option)
        assert f"(default: {default})" in text[i : i + 200], option
    assert "--port " not in text  # the router's port is --router-port, beside --dashboard-port


@pytest.mark.parametrize(
    "argv",
    [
        ["up", "--router-port", "0"],
        ["up", "--dashboard-port", "70000"],
        ["up", "--vehicles", "201"],
        ["up", "--per-process", "-1"],
    ],
)
def test_arena_up_refuses_bad_arguments_in_one_line(capsys, argv):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "error" in err and argv[1] in err, err


def test_arena_up_refuses_a_bad_rt_priority_in_one_line(capsys, monkeypatch):
    monkeypatch.setenv("ARENA_RT_PRIORITY", "x")
    assert cli.main(["up", "--vehicles", "0", "--no-dashboard"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "ARENA_RT_PRIORITY='x'" in err, err


def test_children_are_named_by_their_command_line():
    """`ps` tells the children apart: python -m arena vehicle --id v03 ..."""
    kids = launcher.plan(3, 7999, per_process=1)
    for k in kids:
        assert k.argv[:3] == [sys.executable, "-m", "arena"], k.argv
    v03 = next(k for k in kids if k.name == "vehicle v03")
    assert v03.argv[3:6] == ["vehicle", "--id", "v03"]


def test_arena_up_refuses_a_router_port_already_taken():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run(
            [*launcher.ARENA, "up", "--vehicles", "0", "--no-dashboard"]
            + ["--router-port", str(port)],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip()
    assert err.count("\n") == 0 and f"port {port} is taken" in err, err


def test_status_shows_each_vehicles_owner_and_lease_epoch():
    from msgspec.structs import replace

    rows = [
        {
            "id": "v01",
            "telemetry": replace(_tel("offboard", "none"), owner="ground", lease_epoch=2),
        },
        {"id": "v02", "telemetry": _tel("idle", "calibrating")},
    ]
    lines = commands.format_status(rows).splitlines()
    assert lines[0].split()[3] == "owner"
    assert [line.split()[3] for line in lines[1:]] == ["ground#2", "-"]


@pytest.mark.live
def test_arena_up_warns_when_it_may_not_schedule_in_real_time(tmp_path):
    """Without CAP_SYS_NICE (dropped here with setpriv) the fleet runs, and says what it risks."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = ["setpriv", "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice", *launcher.ARENA]
    argv += ["up", "--vehicles", "0", "--no-dashboard", "--router-port", str(port)]
    argv += ["--duration", "1", "--state-dir", str(tmp_path / "state")]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "no permission for real-time scheduling" in r.stderr, r.stderr
