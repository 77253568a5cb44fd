"""services.link: the router's transition table, row by row."""

import pytest

from services.link import RouterWatch
from services.settings import RouterLink

LINK = RouterLink(wait_s=10.0, peers_back_s=5.0)

# (state, since, connected, now) -> (next state, since)
ROWS = [
    ("connected", 0.0, False, 3.0, "gone", 3.0),
    ("back", 1.0, False, 3.0, "gone", 3.0),
    ("gone", 1.0, True, 4.0, "back", 4.0),
    ("gone", 1.0, False, 11.0, "gone", 1.0),  # wait_s not yet past
    ("gone", 1.0, False, 11.5, "lost", 1.0),
    ("lost", 1.0, True, 30.0, "back", 30.0),
    ("lost", 1.0, False, 30.0, "lost", 1.0),
    ("back", 1.0, True, 5.5, "back", 1.0),  # the other services still have time
    ("back", 1.0, True, 6.0, "connected", 1.0),
    ("connected", 0.0, True, 9.0, "connected", 0.0),
]


@pytest.mark.parametrize(("state", "since", "connected", "now", "next_state", "next_since"), ROWS)
def test_each_transition(state, since, connected, now, next_state, next_since) -> None:
    watch = RouterWatch(LINK, state=state, since=since)
    assert watch.look(connected, now) == next_state and watch.since == next_since


def test_an_outage_is_timed_from_its_start() -> None:
    watch = RouterWatch(LINK)
    watch.look(False, 2.0)
    watch.look(False, 4.0)
    assert watch.look(True, 6.5) == "back" and watch.last_outage_s == 4.5


def test_the_settings_refuse_a_settle_time_past_the_peers_return() -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="settle_s must be shorter than peers_back_s"):
        RouterLink(settle_s=20.0, peers_back_s=15.0)


def test_docs_architecture_shows_this_table() -> None:
    from pathlib import Path

    import services.link as module

    table = "\n".join(line for line in module.__doc__.splitlines() if line.startswith("|"))
    assert table in (Path(__file__).resolve().parents[2] / "docs" / "architecture.md").read_text()
