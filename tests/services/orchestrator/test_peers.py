"""services.orchestrator.peers: the PT's and the twin's health, table-driven over every state and event."""

from __future__ import annotations

import pytest

from services.orchestrator.peers import PtWatch, TwinWatch

LOST_AFTER = 15.0


@pytest.mark.parametrize(("state", "since", "event", "now", "expected", "expected_since"), [
    ("up", 0.0, ("token", False), 100.0, "gone", 100.0),
    ("up", 0.0, ("token", True), 100.0, "up", 0.0),
    ("gone", 100.0, ("token", True), 105.0, "up", 100.0),
    ("gone", 100.0, ("token", False), 105.0, "gone", 100.0),  # a second "gone" changes nothing
    ("gone", 100.0, ("decide", True, None), 115.0, "up", 100.0),  # a liveliness query finds it
    ("gone", 100.0, ("decide", False, 110.0), 115.0, "gone", 115.0),  # it answered since: the wait starts again
    ("gone", 100.0, ("decide", False, 99.0), 115.0, "lost", 100.0),  # its last answer is older than the token's going
    ("gone", 100.0, ("decide", False, None), 115.0, "lost", 100.0),
    ("up", 0.0, ("decide", False, None), 115.0, "up", 0.0),  # only a gone PT can be lost
    ("lost", 100.0, ("token", True), 120.0, "lost", 100.0),  # lost is final
    ("ended", 0.0, ("token", False), 120.0, "ended", 0.0),  # after the run's end nothing is lost
])  # fmt: skip
def test_the_pt_watch_transitions(state, since, event, now, expected, expected_since) -> None:
    watch = PtWatch(LOST_AFTER, state, since)
    if event[0] == "token":
        watch.token(event[1], now)
    else:
        watch.decide(event[1], event[2], now)
    assert (watch.state, watch.gone_since) == (expected, expected_since)


def test_the_deadline_is_due_only_for_a_pt_gone_that_long() -> None:
    watch = PtWatch(LOST_AFTER)
    assert not watch.due(1000.0)
    watch.token(False, 100.0)
    assert not watch.due(114.9) and watch.due(115.0)
    watch.ended()
    assert not watch.due(1000.0) and watch.state == "ended"


GRACE = 2.0


@pytest.mark.parametrize(("state", "since", "event", "now", "expected", "there"), [
    ("up", 0.0, ("token", False), 100.0, "gone", True),
    ("up", 0.0, ("token", True), 100.0, "up", True),
    ("gone", 100.0, ("token", True), 101.0, "up", True),  # a router restart's blink
    ("gone", 100.0, ("token", False), 101.0, "gone", True),  # a second "gone" keeps the first time
    ("gone", 100.0, ("look", None), 101.9, "gone", True),  # within the grace: a call still waits
    ("gone", 100.0, ("look", None), 102.0, "away", False),  # past it: every call gives up
    ("away", 100.0, ("token", False), 110.0, "away", False),
    ("away", 100.0, ("token", True), 110.0, "up", True),  # a restarted twin
])  # fmt: skip
def test_the_twin_watch_transitions(state, since, event, now, expected, there) -> None:
    watch = TwinWatch(GRACE, state, since)
    if event[0] == "token":
        watch.token(event[1], now)
    assert watch.there(now) is there and watch.state == expected
    assert watch.gone_since == (since if state != "up" or event[1] is not False else now)
