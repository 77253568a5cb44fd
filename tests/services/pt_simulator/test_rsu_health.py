"""services.pt_simulator.rsu_health: the RSUs' transition table, row by row."""

import pytest

from services.pt_simulator.rsu_health import RsuHealth

RESTART_S = 30.0


def _at(state: str, since: float = 0.0) -> RsuHealth:
    health = RsuHealth(2, RESTART_S)
    health.states[0], health.since[0] = state, since
    return health


@pytest.mark.parametrize(("state", "event", "next_state"), [
    ("serving", "token_back", "restarted"),
    ("restoring", "token_back", "restoring"),  # the restore under way reaches the new process
    ("restarted", "due", "restoring"),
    ("serving", "due", "serving"),
    ("serving", "restoring", "restoring"),  # a request failed, or its reply was not the mirror
    ("restarted", "restoring", "restoring"),
    ("lost", "restoring", "lost"),
    ("restoring", "confirmed", "serving"),
    ("serving", "confirmed", "serving"),
    ("restoring", "unconfirmed in time", "restoring"),
    ("restoring", "unconfirmed too late", "lost"),
])
def test_each_transition(state: str, event: str, next_state: str) -> None:
    health = _at(state, since=100.0)
    match event:
        case "token_back":
            health.token_back(0)
        case "due":
            assert health.due(200.0) == ([0] if state == "restarted" else [])
        case "restoring":
            health.restoring(0, 200.0)
        case "confirmed":
            health.confirmed(0)
        case "unconfirmed in time":
            assert health.unconfirmed(0, 100.0 + RESTART_S) == "restoring"
        case "unconfirmed too late":
            assert health.unconfirmed(0, 100.0 + RESTART_S + 0.1) == "lost"
    assert health.states[0] == next_state and health.states[1] == "restoring"
    if next_state == "restoring" and state != "restoring":
        assert health.since[0] == 200.0  # its deadline counts from this event



def test_docs_architecture_shows_this_table() -> None:
    from pathlib import Path

    import services.pt_simulator.rsu_health as module

    table = "\n".join(line for line in module.__doc__.splitlines() if line.startswith("|"))
    assert table in (Path(__file__).resolve().parents[3] / "docs" / "architecture.md").read_text()
