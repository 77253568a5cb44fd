"""The peers' health as the orchestrator sees it, each a transition table.

**The PT** (`PtWatch`): when a PT whose liveliness token went is declared lost (the run then ends incomplete with
what was recorded).

| state | event | next | why |
|---|---|---|---|
| up | token gone (before the run's end) | gone since now | |
| gone since g | token back | up | a router restart's blink |
| gone since g | found by a liveliness query | up | after a router restart under load the token's return can reach this session's subscriber late or never, while a query sees it |
| gone since g | answered a status query at a > g | gone since a | the PT is alive; its token may never come back to this session: the wait starts again |
| gone since g | now - g >= lost_after_s, the router connected, neither of the two above | lost | |
| up, gone | the run ended | ended | nothing is lost after the end |

A deadline is only looked at while this session is connected to its router (`step`'s caller checks): cut off from
it, the orchestrator cannot tell a lost PT from its own outage.

**The twin** (`TwinWatch`): whether a twin call still waits for its answer. Zenoh ends a query whose replier's
session goes, but a twin whose session lingers (killed mid-call, its router connection not yet timed out) would
hold a call for its whole `twin_timeout_s`; a call gives up once the twin's token has been gone `grace_s`.

| state | event | next | why |
|---|---|---|---|
| up | token gone | gone since now | |
| gone since g | token back | up | a router restart's blink |
| gone since g | now - g >= grace_s | away | every call waiting on the twin gives up (`there` is False) |
| away | token back | up | a restarted twin: the next job calls it again |
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

PtState = Literal["up", "gone", "lost", "ended"]
TwinState = Literal["up", "gone", "away"]


@dataclass
class PtWatch:
    lost_after_s: float
    state: PtState = "up"
    gone_since: float = 0.0  # time.monotonic(): when the token went, or when the PT last answered since

    def token(self, alive: bool, now: float) -> bool:
        """The PT's token came (alive) or went; True when this changed the state."""
        if alive and self.state == "gone":
            self.state = "up"
            return True
        if not alive and self.state == "up":
            self.state, self.gone_since = "gone", now
            return True
        return False

    def due(self, now: float) -> bool:
        """Whether the token has been gone long enough to ask the two last questions (`decide`)."""
        return self.state == "gone" and now - self.gone_since >= self.lost_after_s

    def decide(self, found: bool, answered_at: float | None, now: float) -> PtState:
        """Past the deadline: `found` (a liveliness query sees the token), `answered_at` (time.monotonic() of the
        PT's last answer to a status query, None for none); returns the new state."""
        if self.state != "gone":
            return self.state
        if found:
            self.state = "up"
        elif answered_at is not None and answered_at > self.gone_since:
            self.gone_since = now
        else:
            self.state = "lost"
        return self.state

    def ended(self) -> None:
        """The run ended: from now on nothing is lost."""
        self.state = "ended"


@dataclass
class TwinWatch:
    grace_s: float
    state: TwinState = "up"
    gone_since: float = 0.0  # time.monotonic() when the token went

    def token(self, alive: bool, now: float) -> None:
        """The twin's token came (alive) or went."""
        if alive:
            self.state = "up"
        elif self.state == "up":  # Zenoh's callback thread, while a call reads `there`: the time first
            self.gone_since = now
            self.state = "gone"

    def there(self, now: float) -> bool:
        """Whether a call may still wait for the twin (False once away)."""
        if self.state == "gone" and now - self.gone_since >= self.grace_s:
            self.state = "away"
        return self.state != "away"
