"""proto.keys: the key space under twinloop/<deployment>/, and the segments it accepts."""

from __future__ import annotations

import pytest

from proto import Keys


@pytest.mark.parametrize("name", ["a/b", "*", "**", "", "x y", "dep$", "a?b"])
def test_deployment_segment_validated(name: str) -> None:
    with pytest.raises(ValueError, match="deployment"):
        Keys(name)


def test_deployment_default_and_valid() -> None:
    assert Keys().root == "twinloop/default"
    assert Keys("ci-run_2.b").root == "twinloop/ci-run_2.b"


@pytest.mark.parametrize("vid", ["a/b", "*", "v**", ""])
def test_agent_state_rejects_bad_ids(vid: str) -> None:
    with pytest.raises(ValueError, match="vehicle id"):
        Keys("d").agent_state(vid)
    with pytest.raises(ValueError):
        Keys("d").alive("host", vid)


@pytest.mark.parametrize("tail", ["host/*/z1", "host/h1/*", "host/**", "host/h1/z1/extra", "host/h 1/z1"])
def test_a_claim_key_of_anything_but_one_name_and_one_session_is_refused(tail: str) -> None:
    k = Keys("d")
    assert k.claimed(k.claim("host", "h1", "z1")) == ("twinloop/d/host/h1", "z1")
    with pytest.raises(ValueError, match="is not twinloop/d/claim"):
        k.claimed(f"twinloop/d/claim/{tail}")


@pytest.mark.parametrize("name", ["*", "h 1", "höst", "", "a/b"])
def test_is_chunk_is_check_chunks_rule(name: str) -> None:
    from proto.keys import check_chunk, is_chunk

    assert not is_chunk(name) and is_chunk("host-1.b_2")
    with pytest.raises(ValueError):
        check_chunk(name, "host id")


def _all_keys(k: Keys) -> dict[str, str]:
    return {
        "pt_scenario": k.pt_scenario, "pt_clock": k.pt_clock, "pt_phase": k.pt_phase, "pt_control": k.pt_control,
        "pt_held": k.pt_held, "pt_snapshot": k.pt_snapshot, "pt_done": k.pt_done, "metrics_tasks": k.metrics_tasks,
        "rsu_status": k.rsu_status(3), "rsu_offload": k.rsu_offload(3), "rsu_event": k.rsu_event(3),
        "rsu_restore": k.rsu_restore(3), "host_assign": k.host_assign("h1"), "host_release": k.host_release("h1"),
        "host_decide": k.host_decide("h1"), "host_outcome": k.host_outcome("h1"),
        "agent_state": k.agent_state("v1"), "agent_state_all": k.agent_state_all,
        "twin_snapshot": k.twin("snapshot"), "twin_progress": k.twin_progress,
        "alive": k.alive("rsu", "3"), "alive_all": k.alive_all("host"),
    }  # fmt: skip


def test_every_key_is_under_the_deployment_root() -> None:
    a, b = _all_keys(Keys("alpha")), _all_keys(Keys("beta"))
    for name, key in a.items():
        assert key.startswith("twinloop/alpha/"), name
        assert b[name] == "twinloop/beta/" + key.removeprefix("twinloop/alpha/"), name
    assert len(set(a.values())) == len(a)  # no two roles share a key
    assert a["rsu_status"] == "twinloop/alpha/rsu/3/status"
    assert a["agent_state"] == "twinloop/alpha/agent/v1/state"
    assert a["alive_all"] == "twinloop/alpha/alive/host/*"


def test_keys_match_the_table() -> None:
    rel = {n: k.removeprefix("twinloop/d/") for n, k in _all_keys(Keys("d")).items()}
    assert rel == {
        "pt_scenario": "pt/scenario", "pt_clock": "pt/clock", "pt_phase": "pt/phase", "pt_control": "pt/control",
        "pt_held": "pt/held", "pt_snapshot": "pt/snapshot", "pt_done": "pt/done", "metrics_tasks": "metrics/tasks",
        "rsu_status": "rsu/3/status", "rsu_offload": "rsu/3/offload", "rsu_event": "rsu/3/event",
        "rsu_restore": "rsu/3/restore", "host_assign": "host/h1/assign", "host_release": "host/h1/release", "host_decide": "host/h1/decide",
        "host_outcome": "host/h1/outcome", "agent_state": "agent/v1/state", "agent_state_all": "agent/*/state",
        "twin_snapshot": "twin/snapshot", "twin_progress": "twin/progress", "alive": "alive/rsu/3",
        "alive_all": "alive/host/*",
    }  # fmt: skip


def test_a_key_shape_names_no_instance() -> None:
    from proto.keys import key_shape

    assert key_shape("twinloop/d/host/h1/decide") == "twinloop/d/host/*/decide"
    assert key_shape("twinloop/d/claim/host/flood7/ab12") == "twinloop/d/claim/host/*/*"
    assert key_shape("twinloop/d/alive/host/bad name") == "twinloop/d/alive/host/*"
    assert key_shape("twinloop/d/agent/veh0001/state") == "twinloop/d/agent/*/state"
    assert key_shape("twinloop/d/pt/control") == "twinloop/d/pt/control" and key_shape("x") == "x"
