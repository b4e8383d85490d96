"""The command-line values every arena tool shares: Zenoh endpoints, arena names and ids.

A bad value is a :class:`UsageError`: the `arena` command prints it as one line naming what is
wrong and exits with status 2.
"""

from __future__ import annotations

import os
import re

DEFAULT_ROUTER_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_ROUTER_PORT}"
"""The router every tool connects to unless told otherwise: loopback, Zenoh's port."""
CONNECT_ENV = "ARENA_CONNECT"


def default_connect() -> str:
    """``--connect``'s default: ``$ARENA_CONNECT`` (a container sets it to its arena's router, so
    `docker compose exec offboard arena status` needs no option), else :data:`DEFAULT_ENDPOINT`."""
    return os.environ.get(CONNECT_ENV, "").strip() or DEFAULT_ENDPOINT


_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|ws|unixsock-stream)/\S+$")
_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


class UsageError(Exception):
    """A bad argument or input file: reported as one line, exit status 2."""


def endpoints(value: str | list[str] | None, what: str = "connect") -> list[str]:
    """Zenoh endpoints from one or more (comma-separated) ``--<what>`` values."""
    if not value:
        return []
    out = []
    for v in value if isinstance(value, list) else [value]:
        for e in v.split(","):
            e = e.strip()
            if not _ENDPOINT.match(e):
                raise UsageError(
                    f"--{what}: {e!r} is not a Zenoh endpoint (e.g. {DEFAULT_ENDPOINT})"
                )
            out.append(e)
    return out


def arena_name(a: str) -> str:
    """An ``--arena`` name: the key prefix of one arena."""
    if not _ID.match(a):
        raise UsageError(f"--arena: {a!r} must be 1-64 letters, digits, '_' or '-'")
    return a


def vehicle_id(vid: str, what: str = "--id") -> str:
    """A vehicle id (a key chunk)."""
    if not _ID.match(vid):
        raise UsageError(f"{what}: {vid!r} must be 1-64 letters, digits, '_' or '-'")
    return vid


def in_range(name: str, value: float, lo: float, hi: float, unit: str = "") -> float:
    """``value`` if lo <= value <= hi, else a UsageError naming ``--name`` and the range."""
    if not lo <= value <= hi:
        u = f" {unit}" if unit else ""
        raise UsageError(f"--{name} must be in {lo:g}..{hi:g}{u}, got {value:g}")
    return value


def add_access_options(p) -> None:
    """``--state-dir`` and ``--insecure``: where a command finds its credential, or none."""
    p.add_argument(
        "--state-dir",
        metavar="DIR",
        default=None,
        help="the arena's credentials (default $ARENA_STATE_DIR, else ~/.local/state/zenoh-arena)",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="no authentication and no access control: anyone who reaches the router may "
        "command any vehicle (with a warning)",
    )


def credential(args, role: str, ids: list[str] | None = None):
    """The credential a command of ``role`` uses (channels.credentials), None with --insecure;
    a missing one is a UsageError naming it."""
    import sys

    from channels import credentials

    if getattr(args, "insecure", False):
        print(
            f"arena {args.command}: warning: --insecure: no authentication, no access control",
            file=sys.stderr,
        )
        return None
    try:
        store = credentials.load(getattr(args, "state_dir", None))
        return store.for_role(role, getattr(args, "arena", "fma"), ids)
    except credentials.CredentialError as exc:
        raise UsageError(str(exc)) from None
