"""Who may send what on the bus: the access rules, one row per (role, message kind, keys), next to the key table.

Every service has its own Zenoh credentials (transport.auth.usrpwd: the role is the username) and the router's
`access_control` allows each role exactly the messages it needs, default deny (`router_access_control`).
Ingress (what a session sends into the router) is where the rules bite; egress (what the router delivers to a
session) is allowed to every known role, since everything delivered was admitted by an ingress rule first.
The same table is in proto/README.md ("Access rules").

Sites (docs/deployment.md, "Two sites"): a site's router may link to another site's router. The linked router
is the subject `router` (LINK), known by its certificate alone: a router that opens the link authenticates with
the `router` password, but the router it connects to shows none on that side, so only the certificate names
both ends. A link forwards what the other site's clients sent, each checked there by its own role's rules; the
router at this end admits from it only what the roles of the other site (SITES) may send, so a router, or a
client of a role, that is not at the other site gains nothing by the link.

Zenoh's advanced pub/sub (the PT's metrics, holds and end) runs on internal keys under `<key>/@adv/**` (a chunk
that starts with `@` is only matched by itself, never by `**`): its publisher declares a queryable and a
liveliness token there, its subscriber queries and watches them.
"""

from __future__ import annotations

from dataclasses import dataclass

from proto.keys import ROOT, Keys

ROLES = ("pt", "rsu", "host", "twin", "orchestrator")
# Each RSU has an identity of its own (the set of names is fixed), `rsu<j>`: its rules are ONE_RSU's with <j> its
# number, so that one RSU's credentials serve and declare only under its own name. The role `rsu` is the
# supervisor's that starts them (and the TLS certificate every RSU process shows). A scenario with more RSUs than
# RSU_IDENTITIES cannot run on a secured bus (the supervisor says so).
ONE_RSU = "rsu<j>"
RSU_IDENTITIES = 32


def rsu_identity(j: int) -> str:
    return f"rsu{j}"


IDENTITIES = (*ROLES, *(rsu_identity(j) for j in range(RSU_IDENTITIES)))  # every username of a deployment
LINK = "router"  # a linked site's router (mutual TLS only: its certificate names it)
SITES = {"edge": ("pt", "rsu", "host"), "twin": ("twin", "orchestrator")}  # the roles each site of two runs
ADV = "@adv/**"  # the advanced pub/sub internals of a key (see the module docstring)
PUBLISH = ("put", "delete")
SERVE = ("declare_queryable", "reply")
WATCH = ("declare_liveliness_subscriber", "liveliness_query")
EVERY_MESSAGE = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                 "declare_liveliness_subscriber", "liveliness_query")


@dataclass(frozen=True)
class Rule:
    """Role `role` may send `messages` on the keys `suffixes` (under twinloop/<deployment>/)."""

    role: str
    messages: tuple[str, ...]
    suffixes: tuple[str, ...]
    why: str


def _advanced_publisher(role: str, *keys: str) -> list[Rule]:
    return [Rule(role, (*PUBLISH, "reply"), keys, "advanced publications (its cache answers with the samples)"),
            Rule(role, (*SERVE, "liveliness_token"), tuple(f"{k}/{ADV}" for k in keys), "their cache and presence")]


def _advanced_subscriber(role: str, *keys: str) -> list[Rule]:
    return [Rule(role, ("declare_subscriber",), keys, "advanced subscriptions"),
            Rule(role, ("declare_subscriber", "query", *WATCH), tuple(f"{k}/{ADV}" for k in keys),
                 "their publishers' caches, heartbeats and presence")]


RULES: tuple[Rule, ...] = (
    # the PT: the clock and the world; it asks the hosts and the RSUs every tick
    Rule("pt", PUBLISH, ("pt/clock", "pt/phase", "pt/fleet"), "the clock, phase changes, positions"),
    *_advanced_publisher("pt", "pt/held", "pt/done", "metrics/tasks"),
    Rule("pt", SERVE, ("pt/scenario", "pt/control", "pt/snapshot"), "the run, control, Phi's world part"),
    Rule("pt", ("query",), ("host/*/*", "rsu/*/restore", "rsu/*/event", "rsu/*/offload", "agent/*/state"),
         "the tick's requests, placements, restores, backups and checkpoints"),
    Rule("pt", ("liveliness_token",), ("alive/pt/pt",), "its presence"),
    Rule("pt", WATCH, ("alive/host/*", "alive/rsu/*"), "hosts and RSUs coming and going"),
    Rule("pt", WATCH, ("claim/host/*/*", "claim/rsu/*/*"), "the session that answers for each host and RSU"),
    # the RSUs' supervisor, and each RSU <j> under its own name: answers the PT, and the twin's status reads
    Rule("rsu", ("query",), ("pt/scenario",), "the run: how many RSUs to start"),
    Rule("rsu", WATCH, ("alive/rsu/*",), "the supervisor waits for its RSUs"),
    Rule(ONE_RSU, ("query",), ("pt/scenario",), "the run"),
    Rule(ONE_RSU, SERVE, ("rsu/<j>/restore", "rsu/<j>/event", "rsu/<j>/offload", "rsu/<j>/status"), "its queue"),
    Rule(ONE_RSU, ("liveliness_token",), ("alive/rsu/<j>", "claim/rsu/<j>/*"), "its presence, its session"),
    # a vehicle host: its vehicles' agents
    Rule("host", ("query",), ("pt/scenario",), "the run"),
    Rule("host", ("declare_subscriber",), ("pt/clock",), "a host joining later waits for its time"),
    Rule("host", SERVE, ("host/*/assign", "host/*/release", "host/*/decide", "host/*/outcome", "agent/*/state"),
         "the PT's requests, and its agents' states"),
    Rule("host", ("liveliness_token",), ("alive/host/*", "claim/host/*/*"), "its presence, its session"),
    Rule("host", WATCH, ("alive/pt/pt",), "a leaving host looks for the PT"),
    # the twin: snapshots and syncs
    Rule("twin", ("query",), ("pt/scenario", "pt/snapshot", "rsu/*/status", "agent/*/state"),
         "Phi: the world, the RSUs, every agent (GET), and the sync (SET)"),
    Rule("twin", SERVE, ("twin/snapshot", "twin/train", "twin/sync", "twin/cancel", "twin/status", "twin/whatif",
                         "twin/whatif_result", "twin/whatif_cancel"), "its jobs and what-if queries"),
    Rule("twin", PUBLISH, ("twin/progress",), "training progress"),
    Rule("twin", ("liveliness_token",), ("alive/twin/twin",), "its presence"),
    # the orchestrator: drives the PT's holds and the twin's jobs, records the run
    Rule("orchestrator", ("query",), ("pt/scenario", "pt/control", "twin/*"), "the run, holds, jobs"),
    Rule("orchestrator", ("declare_subscriber",), ("pt/fleet", "twin/progress"), "the dashboard"),
    *_advanced_subscriber("orchestrator", "pt/held", "pt/done", "metrics/tasks"),
    Rule("orchestrator", WATCH, ("alive/pt/pt", "alive/rsu/*", "alive/twin/*"), "who is up"),
    Rule("orchestrator", ("liveliness_token",), ("alive/orchestrator/orchestrator",), "its presence"),
)


def family(role: str) -> str:
    """The role a rule's subject belongs to (ONE_RSU's identities are the RSUs')."""
    return "rsu" if role == ONE_RSU else role


def for_rsu(rule: Rule, j: int | str) -> Rule:
    """ONE_RSU's `rule` for RSU j (`*`: for every RSU, as a linked router forwards them)."""
    return Rule(rsu_identity(j) if isinstance(j, int) else rule.role, rule.messages,
                tuple(s.replace("<j>", str(j)) for s in rule.suffixes), rule.why)


def subject_rules() -> tuple[Rule, ...]:
    """RULES with ONE_RSU's expanded to every RSU identity."""
    return tuple(x for r in RULES for x in ([for_rsu(r, j) for j in range(RSU_IDENTITIES)] if r.role == ONE_RSU
                                            else [r]))


def link_rules(other_site: str) -> tuple[Rule, ...]:
    """What a linked router may send: the rules of the roles at the other site, as its (LINK's)."""
    return tuple(Rule(LINK, r.messages, for_rsu(r, "*").suffixes, f"{other_site} site's {r.role}: {r.why}")
                 for r in RULES if family(r.role) in SITES[other_site])


def router_access_control(deployment: str, certificates: bool = False, linked_site: str | None = None) -> dict:
    """The router's `access_control` section for one deployment (`*`: every deployment on this router, as in
    compose): RULES for ingress, egress open to every identity, everything else denied (a client with no known
    username matches no subject). `certificates` (mutual TLS): a role's rules apply only to a session whose
    username and certificate's common name are both that role (an RSU's: its identity and `rsu`), and a router of
    `linked_site` (LINK, known by its certificate) may send what that site's roles may (`link_rules`); without
    certificates no link is allowed."""
    root = f"{ROOT}/*" if deployment == "*" else Keys(deployment).root
    rules, policies = [], []
    linked = link_rules(linked_site) if certificates and linked_site is not None else ()
    for i, r in enumerate((*subject_rules(), *linked)):
        rules.append({"id": f"r{i}", "permission": "allow", "flows": ["ingress"], "messages": list(r.messages),
                      "key_exprs": [f"{root}/{s}" for s in r.suffixes]})
        policies.append({"rules": [f"r{i}"], "subjects": [r.role]})
    subjects = [{"id": name, "usernames": [name],
                 **({"cert_common_names": ["rsu" if name not in ROLES else name]} if certificates else {})}
                for name in IDENTITIES]
    if linked:
        subjects.append({"id": LINK, "cert_common_names": [LINK]})
    rules.append({"id": "delivery", "permission": "allow", "flows": ["egress"], "messages": list(EVERY_MESSAGE),
                  "key_exprs": [f"{root}/**", f"{root}/**/{ADV}"]})
    policies.append({"rules": ["delivery"], "subjects": [s["id"] for s in subjects]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def readme_table() -> str:
    """The "Access rules" section of proto/README.md (tests/proto/test_acl.py keeps the two the same)."""
    lines = ["## Access rules", "",
             "Each service connects with its own credentials (Zenoh `transport.auth.usrpwd`: the username is its",
             "role; each RSU's is `rsu<j>`, its own, with `<j>` its number in the rules) and the router allows each",
             "role exactly these messages on these keys (under",
             "`twinloop/<deployment>/`) as they enter it; everything else is denied. The router's `access_control` is",
             "generated from `proto/acl.py`, as is this table. `X/@adv/**` are the internal keys of Zenoh's advanced",
             "pub/sub for X. What the router delivers to a session is open to every role: it was admitted by these",
             "rules first. A linked site's router (subject `router`: mutual TLS only; its certificate names it)",
             "forwards what the other site's services sent, each checked by these rules on its own router; it may",
             "send exactly the rules of the other site's roles (edge: pt, rsu, host; twin's site: twin, orchestrator).",
             "",
             "| role | messages | keys | why |", "|---|---|---|---|"]
    lines += [f"| {r.role} | {', '.join(r.messages)} | {', '.join(f'`{k}`' for k in r.suffixes)} | {r.why} |"
              for r in RULES]
    return "\n".join(lines)
