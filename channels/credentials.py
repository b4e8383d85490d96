"""Who may connect to the arena's router: the users of each role, kept in a state directory.

Every process authenticates to the router with Zenoh's user/password scheme, as a user of one role
(:data:`ROLES`); the router's access control (channels.access) then lets each role put and
subscribe only what its keys need. `arena up` (or `arena credentials init`) creates the users on
first use; every `arena` command finds its own credential there.

The state directory is ``--state-dir``, else ``$ARENA_STATE_DIR``, else
``$XDG_STATE_HOME/zenoh-arena``, else ``~/.local/state/zenoh-arena``. It holds, readable by its
owner only:

- ``users.json``: every user with its role, password and (vehicle hosts) vehicle ids;
- ``users.txt``: the same as the router's user/password dictionary (``user:password`` lines).

Vehicle users are per vehicle host: the host of v01..v16 is the user ``vehicles-v01-v16`` and may
publish the telemetry and truth of those 16 vehicles only. Every single id v01..v{SINGLE_IDS} has
a user too, so a vehicle started by hand (`arena vehicle --id v07`) finds one. A live campaign's
processes are the user ``campaign``, confined to the campaign arenas (``campaign-<hex>``).
"""

from __future__ import annotations

import json
import os
import re
import secrets
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

ROLES = (
    "vehicle", "mocap", "ground", "operator", "observer", "campaign", "router", "recorder",
    "replay",
)  # fmt: skip
"""vehicle: a vehicle host; mocap: the motion-capture service; ground: a ground station;
operator: the dashboard and `arena inject` (faults); observer: read-only (`arena status`);
campaign: a live campaign's own processes, in its private arena; router: another host's router
linking to this one (a multi-host arena); recorder: `arena record`, which reads every key but the
leases; replay: `arena replay`, confined to the replay arenas (``replay-<name>``)."""

STATE_ENV = "ARENA_STATE_DIR"
SINGLE_IDS = 32  # v01..v32 (the spawn pads) each have a single-vehicle user
CAMPAIGN_PREFIX = "campaign-"
REPLAY_PREFIX = "replay-"
_USER = re.compile(r"^[A-Za-z0-9_\-]{1,80}$")


class CredentialError(Exception):
    """No usable credential: one line saying what is missing and how to make it."""


@dataclass(frozen=True)
class Credential:
    user: str
    password: str
    role: str
    ids: tuple[str, ...] = ()  # the vehicles of a vehicle host


def state_dir(path: str | os.PathLike | None = None) -> Path:
    """The state directory (see the module docstring)."""
    if path:
        return Path(path).expanduser()
    env = os.environ.get(STATE_ENV, "").strip()
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_STATE_HOME", "").strip()
    base = Path(xdg).expanduser() if xdg else Path.home() / ".local" / "state"
    return base / "zenoh-arena"


def host_user(ids: list[str] | tuple[str, ...]) -> str:
    """The user name of the vehicle host of ``ids``."""
    return f"vehicle-{ids[0]}" if len(ids) == 1 else f"vehicles-{ids[0]}-{ids[-1]}"


def is_campaign_arena(arena: str) -> bool:
    return arena.startswith(CAMPAIGN_PREFIX)


@dataclass
class Store:
    """The users of one state directory."""

    path: Path
    users: dict[str, Credential] = field(default_factory=dict)

    @property
    def users_json(self) -> Path:
        return self.path / "users.json"

    @property
    def dictionary(self) -> Path:
        return self.path / "users.txt"

    @classmethod
    def load(cls, path: Path) -> Store:
        s = cls(path)
        try:
            doc = json.loads(s.users_json.read_text())
        except FileNotFoundError:
            return s
        except (OSError, ValueError) as exc:
            raise CredentialError(f"{s.users_json}: unreadable ({exc})") from None
        for name, u in doc.get("users", {}).items():
            if u.get("role") not in ROLES or not _USER.match(name):
                raise CredentialError(f"{s.users_json}: bad user {name!r}")
            s.users[name] = Credential(name, str(u["password"]), u["role"], tuple(u.get("ids", ())))
        return s

    def add(self, role: str, user: str, ids: tuple[str, ...] = ()) -> Credential:
        """The user ``user`` of ``role`` (created with a fresh password if new)."""
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}")
        c = self.users.get(user)
        if c is None:
            c = self.users[user] = Credential(user, secrets.token_urlsafe(24), role, ids)
        return c

    def ensure(self, hosts: list[list[str]] = ()) -> bool:
        """Every fixed role's user, the single-vehicle users and the given vehicle hosts exist;
        True if any was added (the router must then be (re)started to know them)."""
        n = len(self.users)
        for role in ROLES:
            if role != "vehicle":
                self.add(role, role)
        for k in range(1, SINGLE_IDS + 1):
            vid = f"v{k:02d}"
            self.add("vehicle", host_user([vid]), (vid,))
        for ids in hosts:
            self.add("vehicle", host_user(ids), tuple(ids))
        return len(self.users) != n

    def save(self) -> None:
        """Write users.json and the router's dictionary atomically, readable by the owner only."""
        self.path.mkdir(parents=True, exist_ok=True, mode=0o700)
        doc = {
            "users": {
                c.user: {"role": c.role, "password": c.password, "ids": list(c.ids)}
                for c in self.users.values()
            }
        }
        write_private(self.users_json, json.dumps(doc, indent=1) + "\n")
        write_private(
            self.dictionary, "".join(f"{c.user}:{c.password}\n" for c in self.users.values())
        )

    def for_role(self, role: str, arena: str, ids: list[str] | None = None) -> Credential:
        """The credential a process of ``role`` (a vehicle host of ``ids``) in ``arena`` uses."""
        if is_campaign_arena(arena):
            role, user = "campaign", "campaign"
        elif role == "vehicle":
            user = host_user(ids or [])
        else:
            user = role
        c = self.users.get(user)
        if c is None:
            what = f"vehicles {', '.join(ids or [])}" if role == "vehicle" else f"role {role}"
            add = f" --host {ids[0]}:{len(ids)}" if role == "vehicle" and ids else ""
            raise CredentialError(
                f"no credential for {what} in {self.path}: `arena credentials{add}` creates it "
                "(then restart the router: it knows the users it was started with)"
            )
        return c


def write_private(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def ensure(path: str | os.PathLike | None = None, hosts: list[list[str]] = ()) -> Store:
    """The state directory's users, created on first use (and any missing vehicle host added)."""
    store = Store.load(state_dir(path))
    if store.ensure(hosts) or not store.dictionary.exists():
        store.save()
    return store


def load(path: str | os.PathLike | None = None) -> Store:
    """The state directory's users as they are (none if it has none)."""
    return Store.load(state_dir(path))
