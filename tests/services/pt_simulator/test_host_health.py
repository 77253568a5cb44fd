"""services.pt_simulator.host_health: the hosts' transition table, row by row."""

import pytest

from services.pt_simulator.host_health import HostHealth
from services.pt_simulator.placement import PlacementSettings

SETTINGS = PlacementSettings(max_hosts=2, join_burst=2, join_rate_per_s=1.0, unresponsive_s=10.0)


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _with(state: str | None, clock: Clock) -> HostHealth:
    health = HostHealth(SETTINGS, clock)
    if state is not None:
        health.states["h"] = state
        if state == "passed_over":
            health.passed_over_until["h"] = clock.now + 5.0
    return health


@pytest.mark.parametrize(("state", "event", "next_state"), [
    (None, "token_up", "waiting"),
    ("failed", "token_up", "waiting"),
    ("live", "token_up", "live"),
    ("waiting", "token_gone", None),
    ("live", "token_gone", "live"),  # the caller asks whether it is really gone
    ("failed", "token_gone", "failed"),
    ("live", "left", None),
    ("passed_over", "left", None),
    ("waiting", "admit", "live"),
    ("live", "unanswered", "passed_over"),
    ("waiting", "unanswered", "waiting"),
    ("passed_over", "answered", "live"),
    ("passed_over", "time up", "live"),
    ("passed_over", "time not up", "passed_over"),
    ("live", "failed", "failed"),
    ("passed_over", "failed", "failed"),
    ("waiting", "failed", "failed"),
])
def test_each_transition(state, event, next_state) -> None:
    clock = Clock()
    health = _with(state, clock)
    match event:
        case "token_up":
            assert health.token_up("h")
        case "token_gone":
            assert health.token_gone("h") == state
        case "left":
            health.left("h")
        case "admit":
            assert health.admit() == ["h"]
        case "unanswered":
            health.unanswered("h")
        case "answered":
            health.answered("h")
        case "time up":
            clock.now += 5.0
            assert health.answering() == ["h"]
        case "time not up":
            clock.now += 4.9
            assert health.answering() == []
        case "failed":
            health.failed("h")
    assert health.states.get("h") == next_state


def test_admission_is_bounded_by_max_hosts_and_the_join_rate() -> None:
    clock = Clock()
    health = HostHealth(SETTINGS, clock)
    assert all(health.token_up(h) for h in ("a", "b"))
    assert not health.token_up("c")  # max_hosts names wait already: refused
    assert health.admit() == ["a", "b"] and health.live() == ["a", "b"]
    assert health.token_up("c") and health.admit() == []  # no place under max_hosts
    health.left("a")
    assert health.admit() == [] and health.waiting() == ["c"]  # the burst is spent: a token a second
    clock.now += 1.0
    assert health.admit() == ["c"] and health.live() == ["b", "c"]


def test_failed_hosts_are_forgotten_past_max_hosts_oldest_first() -> None:
    health = HostHealth(SETTINGS, Clock())
    for h in ("a", "b", "c"):
        health.failed(h)
    assert health.states == {"b": "failed", "c": "failed"}


def test_docs_architecture_shows_this_table() -> None:
    from pathlib import Path

    import services.pt_simulator.host_health as module

    table = "\n".join(line for line in module.__doc__.splitlines() if line.startswith("|"))
    assert table in (Path(__file__).resolve().parents[3] / "docs" / "architecture.md").read_text()
