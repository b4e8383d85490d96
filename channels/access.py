"""The router's access control, generated from the key schema (channels.keys), so keys and
permissions cannot drift apart.

Zenoh's ``access_control`` with ``default_permission: deny``: a role may put and subscribe only
what its keys need (docs/architecture.md, principle 7). What a role may do is a list of
:class:`Allow` built from the same key builders the processes use:

- every role: follow fault events, ask for the faults in force, watch liveliness;
- a vehicle host: receive its own vehicles' commands, updates and leases; publish their
  telemetry and truth; declare their liveliness tokens;
- mocap: receive truth, publish poses, serve the fault list;
- ground: receive poses and telemetry, publish commands, updates and leases, serve the faults;
- observer: read telemetry, truth and poses;
- operator: what an observer may, and inject faults;
- recorder: what an observer may, and the commands and updates (never the leases);
- replay: anything inside the replay arenas (``arena/replay-$*/**``), nothing outside;
- campaign: anything inside the campaign arenas (``arena/campaign-$*/**``), nothing outside;
- router: another host's router, which carries every message of its processes.
"""

from __future__ import annotations

from dataclasses import dataclass

from channels import keys
from channels.credentials import CAMPAIGN_PREFIX, REPLAY_PREFIX, Credential, Store

W = keys.WILD
A = "any-arena"  # a placeholder arena the builders accept, widened to every arena below
EVERYTHING = (
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
)  # fmt: skip
BOTH = ("ingress", "egress")


def every_arena(key: str) -> str:
    """A key of :data:`A` widened to every arena (``arena/*/...``): the same builders as
    the processes use, for a rule that holds in any arena."""
    return key.replace(f"{keys.ROOT}/{A}/", f"{keys.ROOT}/{W}/", 1)


@dataclass(frozen=True)
class Allow:
    messages: tuple[str, ...]
    flows: tuple[str, ...]
    key_exprs: tuple[str, ...]
    permission: str = "allow"  # or "deny", which wins over any allow


def publish(*key_exprs: str) -> list[Allow]:
    """Put on these keys."""
    return [Allow(("put", "delete"), ("ingress",), key_exprs)]


def subscribe(*key_exprs: str) -> list[Allow]:
    return [
        Allow(("declare_subscriber",), ("ingress",), key_exprs),
        Allow(("put", "delete"), ("egress",), key_exprs),
    ]


def token(*key_exprs: str) -> list[Allow]:
    return [Allow(("liveliness_token",), ("ingress",), key_exprs)]


def watch_alive(*key_exprs: str) -> list[Allow]:
    return [
        Allow(("liveliness_query", "declare_liveliness_subscriber"), ("ingress",), key_exprs),
        Allow(("liveliness_token", "reply"), ("egress",), key_exprs),
    ]


def serve(*key_exprs: str) -> list[Allow]:
    """Answer queries on these keys (a queryable)."""
    return [
        Allow(("declare_queryable", "reply"), ("ingress",), key_exprs),
        Allow(("query",), ("egress",), key_exprs),
    ]


def ask(*key_exprs: str) -> list[Allow]:
    """Query these keys."""
    return [
        Allow(("query",), ("ingress",), key_exprs),
        Allow(("reply",), ("egress",), key_exprs),
    ]


def _everyone() -> list[Allow]:
    return [
        # who subscribes or answers where (a publisher's matching status, a querier's routes):
        # the declarations are forwarded as declared, often wider than any one role's keys
        Allow(("declare_subscriber", "declare_queryable"), ("egress",), (f"{keys.ROOT}/**",)),
        *subscribe(keys.fault(A, W, W)),
        *ask(keys.faults(A)),
        *watch_alive(keys.alive(A, W, W)),
    ]


def _observe() -> list[Allow]:
    return subscribe(
        keys.telemetry(A, W), keys.truth(A, W), keys.mocap(A, W), keys.batch(A, W, "truth"),
        keys.batch(A, keys.MOCAP_SOURCE, "mocap"), keys.batch(A, W, "telemetry"),
    )  # fmt: skip


def permissions(c: Credential) -> list[Allow]:
    """What the user ``c`` may do."""
    if c.role == "campaign":
        return [Allow(EVERYTHING, BOTH, (f"{keys.ROOT}/{CAMPAIGN_PREFIX}$*/**",))]
    if c.role == "replay":
        return [Allow(EVERYTHING, BOTH, (f"{keys.ROOT}/{REPLAY_PREFIX}$*/**",))]
    if c.role == "router":
        return [Allow(EVERYTHING, BOTH, (f"{keys.ROOT}/**",))]
    # the campaign arenas are the campaigns' own: no other role reaches into them
    out = [Allow(EVERYTHING, BOTH, (f"{keys.ROOT}/{CAMPAIGN_PREFIX}$*/**",), "deny")]
    out += _everyone()
    if c.role == "vehicle":
        for vid in c.ids:
            out += subscribe(keys.cmd(A, vid), keys.update(A, vid), keys.lease(A, vid))
            out += subscribe(keys.batch(A, vid, "cmd"), keys.batch(A, vid, "update"))
            out += publish(keys.telemetry(A, vid), keys.truth(A, vid), keys.batch(A, vid, "truth"))
            out += publish(keys.batch(A, vid, "telemetry"))
            out += token(keys.alive(A, "vehicle", vid))
    elif c.role == "mocap":
        out += subscribe(keys.batch(A, W, "truth"))
        out += publish(keys.batch(A, keys.MOCAP_SOURCE, "mocap"), keys.mocap(A, W))
        out += token(keys.alive(A, "mocap", W))
        out += serve(keys.faults(A))
    elif c.role == "ground":
        out += subscribe(keys.batch(A, keys.MOCAP_SOURCE, "mocap"), keys.telemetry(A, W))
        out += subscribe(keys.batch(A, W, "telemetry"))
        out += publish(keys.cmd(A, W), keys.update(A, W), keys.lease(A, W))
        out += publish(keys.batch(A, W, "cmd"), keys.batch(A, W, "update"))
        out += token(keys.alive(A, "offboard", W))
        out += serve(keys.faults(A))
    elif c.role == "recorder":
        out += _observe()
        out += subscribe(keys.cmd(A, W), keys.update(A, W))
        out += subscribe(keys.batch(A, W, "cmd"), keys.batch(A, W, "update"))
    elif c.role in ("observer", "operator"):
        out += _observe()
        out += subscribe(keys.replay(A, "state"))
        if c.role == "operator":
            out += publish(keys.replay(A, "control"))  # the dashboard's replay bar
            out += publish(keys.fault(A, W, W))
            out += serve(keys.faults(A))
    return out


def router_acl(store: Store, linked: list[str] = ()) -> dict:
    """The router's ``access_control`` configuration for every user of ``store``, and for the
    routers this one links to (by their Zenoh ids ``linked``: channels.session.hub_id)."""
    rules, subjects, policies = [], [], []
    if linked:
        rules.append(
            {
                "id": "linked",
                "messages": list(EVERYTHING),
                "flows": list(BOTH),
                "permission": "allow",
                "key_exprs": [f"{keys.ROOT}/**"],
            }
        )
        subjects.append({"id": "linked", "zids": list(linked)})
        policies.append({"id": "linked", "rules": ["linked"], "subjects": ["linked"]})
    for n, c in enumerate(sorted(store.users.values(), key=lambda c: c.user)):
        subjects.append({"id": f"s{n}", "usernames": [c.user]})
        ids = []
        for j, a in enumerate(permissions(c)):
            rid = f"r{n}-{j}"
            ids.append(rid)
            rules.append(
                {
                    "id": rid,
                    "messages": list(a.messages),
                    "flows": list(a.flows),
                    "permission": a.permission,
                    "key_exprs": [every_arena(k) for k in a.key_exprs],
                }
            )
        policies.append({"id": f"p{n}", "rules": ids, "subjects": [f"s{n}"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
