"""The key-expression schema of the arena: every Zenoh key is built here, never by hand elsewhere.

Layout (``<arena>`` defaults to ``fma``)::

    arena/<arena>/vehicle/<id>/cmd        offboard -> vehicle, command channel (Command)
    arena/<arena>/vehicle/<id>/update     offboard -> vehicle, data channel (StateUpdate)
    arena/<arena>/vehicle/<id>/lease      offboard -> vehicle, take ownership (Lease)
    arena/<arena>/vehicle/<id>/telemetry  vehicle -> anyone (Telemetry)
    arena/<arena>/vehicle/<id>/truth      vehicle -> mocap service, simulation only (Truth)
    arena/<arena>/vehicle/<id>/events     vehicle -> anyone, discrete events
    arena/<arena>/mocap/<id>              mocap service -> offboard (MocapPose)
    arena/<arena>/fault/<kind>/<target>   fault injection (target is a vehicle id or ``all``)
    arena/<arena>/faults                  queryable: the faults in force now
    arena/<arena>/alive/<role>/<id>       liveliness tokens
    arena/<arena>/batch/<source>/truth    vehicle process -> mocap service, all hosted (TruthBatch)
    arena/<arena>/batch/mocap/mocap       mocap service -> offboard, every visible (MocapBatch)
    arena/<arena>/batch/<source>/telemetry  vehicle process -> anyone, all hosted (TelemetryBatch)
    arena/<arena>/batch/<source>/cmd      offboard -> one vehicle process's vehicles (CommandBatch)
    arena/<arena>/batch/<source>/update   offboard -> one vehicle process's vehicles (UpdateBatch)

A vehicle process's ``<source>`` is its first hosted id. The batched keys carry what the
per-vehicle keys carry, one message per tick for all of a process's vehicles; the per-vehicle
keys stay, for any client that reads or commands one vehicle.

Every chunk supplied by a caller is validated (letters, digits, ``_`` and ``-``, at most 64, the
same rule as :data:`channels.messages.Id`), so a stray ``/``, ``*``, ``$`` or space can never
widen a subscription or publish into someone else's subtree. The single wildcard ``*`` is accepted
only where a function says so, to build subscriptions such as ``vehicle(arena, "*", "telemetry")``.
"""

from __future__ import annotations

import re

DEFAULT_ARENA = "fma"
"""Arena name used when ``arena`` is None (the Flying Machine Arena)."""

ROOT = "arena"

LEAVES: frozenset[str] = frozenset({"cmd", "update", "lease", "telemetry", "truth", "events"})
"""The per-vehicle channels."""

BATCH_LEAVES: frozenset[str] = frozenset({"truth", "mocap", "telemetry", "cmd", "update"})
"""The batched channels: one message per tick for many vehicles (the per-vehicle keys stay)."""

MOCAP_SOURCE = "mocap"
"""The ``source`` chunk of the mocap service's batch key."""

WILD = "*"
"""Zenoh's single-chunk wildcard; ``**`` (any depth) is never produced by these helpers."""

FAULT_ALL = "all"
"""Fault target meaning every vehicle."""

_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def check_id(value: str, what: str = "id", *, wildcard: bool = False) -> str:
    """Return ``value`` if it is a valid key chunk, else raise ValueError naming ``what``.

    With ``wildcard=True`` the single-chunk wildcard ``*`` is accepted too.
    """
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a str, got {type(value).__name__}")
    if wildcard and value == WILD:
        return value
    if not _ID.match(value):
        raise ValueError(
            f"invalid {what} {value!r}: use 1-64 letters, digits, '_' or '-'"
            + (" (or '*')" if wildcard else "")
        )
    return value


def _arena(arena: str | None) -> str:
    return check_id(DEFAULT_ARENA if arena is None else arena, "arena")


def _leaf(leaf: str, *, wildcard: bool) -> str:
    if wildcard and leaf == WILD:
        return leaf
    if leaf not in LEAVES:
        raise ValueError(f"invalid leaf {leaf!r}: expected one of {sorted(LEAVES)}")
    return leaf


def arena_root(arena: str | None = None) -> str:
    """``arena/<arena>``: the prefix of every key of one arena."""
    return f"{ROOT}/{_arena(arena)}"


def vehicle(arena: str | None, id: str, leaf: str) -> str:
    """``arena/<arena>/vehicle/<id>/<leaf>``; ``id`` and ``leaf`` may be ``*`` for subscriptions."""
    vid = check_id(id, "vehicle id", wildcard=True)
    return f"{arena_root(arena)}/vehicle/{vid}/{_leaf(leaf, wildcard=True)}"


def cmd(arena: str | None, id: str) -> str:
    return vehicle(arena, id, "cmd")


def update(arena: str | None, id: str) -> str:
    return vehicle(arena, id, "update")


def lease(arena: str | None, id: str) -> str:
    return vehicle(arena, id, "lease")


def telemetry(arena: str | None, id: str) -> str:
    return vehicle(arena, id, "telemetry")


def truth(arena: str | None, id: str) -> str:
    return vehicle(arena, id, "truth")


def events(arena: str | None, id: str) -> str:
    return vehicle(arena, id, "events")


def mocap(arena: str | None, id: str) -> str:
    """``arena/<arena>/mocap/<id>``; ``id`` may be ``*``."""
    return f"{arena_root(arena)}/mocap/{check_id(id, 'vehicle id', wildcard=True)}"


def batch(arena: str | None, source: str, leaf: str) -> str:
    """``arena/<arena>/batch/<source>/<leaf>``: one message per tick carrying many vehicles.

    ``source`` is the publisher (a vehicle process's first hosted id, or ``mocap``) and may be
    ``*``; ``leaf`` is one of :data:`BATCH_LEAVES`.
    """
    if leaf not in BATCH_LEAVES:
        raise ValueError(f"invalid batch leaf {leaf!r}: expected one of {sorted(BATCH_LEAVES)}")
    return f"{arena_root(arena)}/batch/{check_id(source, 'batch source', wildcard=True)}/{leaf}"


def fault(arena: str | None, kind: str, target: str = FAULT_ALL) -> str:
    """``arena/<arena>/fault/<kind>/<target>``: one fault (its kind is checked by the fault API).

    ``target`` is a vehicle id or :data:`FAULT_ALL`; ``kind`` and ``target`` may be ``*``.
    """
    return (
        f"{arena_root(arena)}/fault/{check_id(kind, 'fault kind', wildcard=True)}"
        f"/{check_id(target, 'fault target', wildcard=True)}"
    )


REPLAY_LEAVES: frozenset[str] = frozenset({"state", "control"})


def replay(arena: str | None, leaf: str) -> str:
    """``arena/<arena>/replay/<leaf>``: a replay's state (``state``) and its controls
    (``control``), in a replay arena."""
    if leaf not in REPLAY_LEAVES:
        raise ValueError(f"invalid replay leaf {leaf!r}: expected one of {sorted(REPLAY_LEAVES)}")
    return f"{arena_root(arena)}/replay/{leaf}"


def faults(arena: str | None = None) -> str:
    """``arena/<arena>/faults``: the queryable answering with the faults currently in force."""
    return f"{arena_root(arena)}/faults"


def alive(arena: str | None, role: str, id: str) -> str:
    """``arena/<arena>/alive/<role>/<id>``: a liveliness token key; role and id may be ``*``."""
    return (
        f"{arena_root(arena)}/alive/{check_id(role, 'role', wildcard=True)}"
        f"/{check_id(id, 'id', wildcard=True)}"
    )


def _chunks(key: object, arena: str | None) -> list[str]:
    text = str(key)  # accepts zenoh.KeyExpr as well as str
    parts = text.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"not an arena key: {text!r}")
    check_id(parts[1], "arena")
    if arena is not None and parts[1] != _arena(arena):
        raise ValueError(f"key {text!r} belongs to arena {parts[1]!r}, not {arena!r}")
    for p in parts[2:]:
        check_id(p, "key chunk")
    return parts


def parse(key: object, arena: str | None = None) -> tuple[str, str]:
    """Return ``(id, leaf)`` of a concrete vehicle or mocap key (leaf ``"mocap"`` for the latter).

    Raise ValueError for anything else, including wildcards, unknown leaves, a malformed id, or a
    key of another arena when ``arena`` is given.
    """
    parts = _chunks(key, arena)
    if len(parts) == 5 and parts[2] == "vehicle":
        return parts[3], _leaf(parts[4], wildcard=False)
    if len(parts) == 4 and parts[2] == "mocap":
        return parts[3], "mocap"
    raise ValueError(f"not a vehicle or mocap key: {str(key)!r}")


def parse_batch(key: object, arena: str | None = None) -> tuple[str, str]:
    """Return ``(source, leaf)`` of a concrete batch key; ValueError otherwise."""
    parts = _chunks(key, arena)
    if len(parts) == 5 and parts[2] == "batch" and parts[4] in BATCH_LEAVES:
        return parts[3], parts[4]
    raise ValueError(f"not a batch key: {str(key)!r}")


def parse_alive(key: object, arena: str | None = None) -> tuple[str, str]:
    """Return ``(role, id)`` of a concrete liveliness key; ValueError otherwise."""
    parts = _chunks(key, arena)
    if len(parts) == 5 and parts[2] == "alive":
        return parts[3], parts[4]
    raise ValueError(f"not a liveliness key: {str(key)!r}")


def parse_fault(key: object, arena: str | None = None) -> tuple[str, str]:
    """Return ``(kind, target)`` of a concrete fault key; ValueError otherwise."""
    parts = _chunks(key, arena)
    if len(parts) == 5 and parts[2] == "fault":
        return parts[3], parts[4]
    raise ValueError(f"not a fault key: {str(key)!r}")
