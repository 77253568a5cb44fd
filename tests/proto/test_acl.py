"""proto/acl.py: the access rules, the router's access_control generated from them, and their README table."""

from __future__ import annotations

from pathlib import Path

from proto.acl import (
    ADV,
    IDENTITIES,
    LINK,
    ONE_RSU,
    ROLES,
    RSU_IDENTITIES,
    RULES,
    SITES,
    family,
    for_rsu,
    readme_table,
    router_access_control,
    subject_rules,
)

ROOT = Path(__file__).resolve().parents[2]


def test_the_readme_lists_exactly_the_rules() -> None:
    assert readme_table() in (ROOT / "proto" / "README.md").read_text()


def test_the_router_denies_by_default_and_allows_each_role_only_its_rules() -> None:
    acl = router_access_control("dep1")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert [s["id"] for s in acl["subjects"]] == list(IDENTITIES) and all(s["usernames"] == [s["id"]]
                                                                          for s in acl["subjects"])
    rules = {r["id"]: r for r in acl["rules"]}
    ingress = [p for p in acl["policies"] if rules[p["rules"][0]]["flows"] == ["ingress"]]
    service_rules = list(subject_rules())  # no link to another site without certificates
    assert len(ingress) == len(service_rules) and all(len(p["subjects"]) == 1 for p in ingress)
    for policy, rule in zip(ingress, service_rules, strict=True):
        r = rules[policy["rules"][0]]
        assert policy["subjects"] == [rule.role] and r["permission"] == "allow"
        assert r["key_exprs"] == [f"twinloop/dep1/{k}" for k in rule.suffixes]  # one deployment's keys only
    delivery = rules["delivery"]
    assert delivery["flows"] == ["egress"] and delivery["key_exprs"] == ["twinloop/dep1/**", f"twinloop/dep1/**/{ADV}"]
    every = router_access_control("*")  # compose: every deployment on its router
    assert every["rules"][0]["key_exprs"][0].startswith("twinloop/*/")


def test_only_the_pt_asks_the_hosts_and_rsus_and_only_the_orchestrator_controls_the_pt() -> None:
    def who(message: str, suffix: str) -> set[str]:
        return {r.role for r in RULES if message in r.messages and suffix in r.suffixes}

    assert who("query", "host/*/*") == {"pt"}
    assert who("query", "rsu/*/offload") == {"pt"}
    assert who("query", "pt/control") == {"orchestrator"}
    assert {r.role for r in RULES if "query" in r.messages and "agent/*/state" in r.suffixes} == {"pt", "twin"}
    assert {r.role for r in RULES if "declare_queryable" in r.messages and any(
        s.startswith("host/") for s in r.suffixes)} == {"host"}
    assert {r.role for r in RULES if "put" in r.messages and any(s.startswith(("pt/", "metrics/"))
                                                                for s in r.suffixes)} == {"pt"}


def test_with_certificates_each_role_needs_both_and_a_linked_router_is_known_by_its_certificate() -> None:
    acl = router_access_control("*", certificates=True, linked_site="twin")
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert all(subjects[r] == {"id": r, "usernames": [r], "cert_common_names": [r]} for r in ROLES)
    assert subjects["rsu7"] == {"id": "rsu7", "usernames": ["rsu7"], "cert_common_names": ["rsu"]}
    # the router that is connected to shows no username on the link: the certificate alone names it
    assert subjects[LINK] == {"id": LINK, "cert_common_names": [LINK]}
    rules = {r["id"]: r for r in acl["rules"]}
    link = [rules[p["rules"][0]] for p in acl["policies"] if p["subjects"] == [LINK]]
    # the edge's router admits from the link exactly what the twin's site's roles may send, nothing more
    expected = [r for r in RULES if family(r.role) in SITES["twin"]]
    assert [(r["messages"], r["key_exprs"]) for r in link] == \
        [(list(e.messages), [f"twinloop/*/{k}" for k in for_rsu(e, "*").suffixes]) for e in expected]
    edge = router_access_control("*", certificates=True, linked_site="edge")  # the twin's site: every RSU's keys
    edge_rules = {r["id"]: r for r in edge["rules"]}
    from_edge = [k for p in edge["policies"] if p["subjects"] == [LINK] for k in edge_rules[p["rules"][0]]["key_exprs"]]
    assert "twinloop/*/rsu/*/status" in from_edge and not any("<j>" in k for k in from_edge)
    assert not any("pt/control" in k and "declare_queryable" in r["messages"] for r in link for k in r["key_exprs"])
    assert LINK in next(p for p in acl["policies"] if p["rules"] == ["delivery"])["subjects"]
    alone = router_access_control("*", certificates=True)  # no linked site: no router gets in
    assert LINK not in [s["id"] for s in alone["subjects"]]


def test_each_rsu_identity_serves_and_declares_only_under_its_own_name() -> None:
    rules = [r for r in subject_rules() if r.role == "rsu3"]
    assert len(rules) == sum(1 for r in RULES if r.role == ONE_RSU) and len(IDENTITIES) == len(ROLES) + RSU_IDENTITIES
    keys = [k for r in rules for k in r.suffixes]
    assert all(k == "pt/scenario" or "/3" in k and "*" not in k.replace("/3/*", "") for k in keys), keys
    assert {r.role for r in subject_rules() if "declare_queryable" in r.messages and "rsu/5/offload" in r.suffixes} \
        == {"rsu5"}
    assert not any("declare_queryable" in r.messages or "liveliness_token" in r.messages
                   for r in RULES if r.role == "rsu")  # the supervisor answers nothing
