"""Each vehicle host's health as the PT sees it, a transition table (`HostHealth`); `placement.Placement` does
what it says with the host's vehicles.

| state | event | next | what the PT does |
|---|---|---|---|
| (none), failed | token up | waiting | refused and counted instead when max_hosts names wait already |
| waiting | token gone | (none) | |
| waiting | admitted: fewer than max_hosts live and a join token (join_burst, refilled at join_rate_per_s) | live | a failed host's stale copies are released first |
| live, passed over | token gone, and a liveliness query does not find it | (none) | its vehicles handed back and placed elsewhere |
| live, passed over | token gone, and a liveliness query finds it | unchanged | a router restart's blink |
| live | an Assign unanswered | passed over until now + unresponsive_s | the Assign fenced; offered vehicles only when no other host answers |
| passed over | an Assign answered | live | |
| passed over until u | now >= u | live | |
| live, passed over, waiting | a tick's request unanswered, a report the PT computes otherwise, a release unanswered twice | failed | its vehicles fenced and restarted elsewhere from their backups |

Every map is bounded: at most max_hosts live and max_hosts waiting; failed hosts past max_hosts are forgotten
oldest first (their fences were sent when they failed).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from services.pt_simulator.placement import PlacementSettings

HostState = Literal["waiting", "live", "passed_over", "failed"]


class HostHealth:
    def __init__(self, settings: PlacementSettings, clock: Callable[[], float]):
        self.settings, self.clock = settings, clock
        self.states: dict[str, HostState] = {}  # in the order each name last changed state (waiting: arrival order)
        self.passed_over_until: dict[str, float] = {}
        self.join_tokens, self.tokens_at = float(settings.join_burst), clock()

    def _set(self, host: str, state: HostState | None) -> None:
        self.states.pop(host, None)
        self.passed_over_until.pop(host, None)
        if state is not None:
            self.states[host] = state

    def _count(self, *states: HostState) -> int:
        return sum(1 for s in self.states.values() if s in states)

    # ---- views ----------------------------------------------------------------------------------------
    def live(self) -> list[str]:
        """The admitted hosts (live or passed over), sorted."""
        return sorted(h for h, s in self.states.items() if s in ("live", "passed_over"))

    def waiting(self) -> list[str]:
        return [h for h, s in self.states.items() if s == "waiting"]

    def answering(self) -> list[str]:
        """The admitted hosts not passed over now (a passed-over host whose time is up is live again)."""
        now = self.clock()
        for host in [h for h, until in self.passed_over_until.items() if until <= now]:
            self._set(host, "live")
        return sorted(h for h, s in self.states.items() if s == "live")

    # ---- events ---------------------------------------------------------------------------------------
    def token_up(self, host: str) -> bool:
        """Its token came; False when it is refused (max_hosts names wait already)."""
        if self.states.get(host) in ("waiting", "live", "passed_over"):
            return True
        if self._count("waiting") >= self.settings.max_hosts:
            return False
        self._set(host, "waiting")
        return True

    def token_gone(self, host: str) -> HostState | None:
        """Its token went: a waiting name is forgotten; the state it was in is returned (the caller asks whether
        an admitted host is really gone, then calls `left`)."""
        state = self.states.get(host)
        if state == "waiting":
            self._set(host, None)
        return state

    def left(self, host: str) -> None:
        self._set(host, None)

    def admit(self) -> list[str]:
        """The waiting hosts admitted now, in arrival order (a place under max_hosts, a join token each)."""
        now, cfg = self.clock(), self.settings
        self.join_tokens = min(float(cfg.join_burst), self.join_tokens + (now - self.tokens_at) * cfg.join_rate_per_s)
        self.tokens_at = now
        admitted = []
        for host in self.waiting():
            if len(self.live()) >= cfg.max_hosts or self.join_tokens < 1.0:
                break
            self.join_tokens -= 1.0
            self._set(host, "live")
            admitted.append(host)
        return admitted

    def unanswered(self, host: str) -> None:
        """It left an Assign unanswered: passed over for unresponsive_s."""
        if self.states.get(host) in ("live", "passed_over"):
            self._set(host, "passed_over")
            self.passed_over_until[host] = self.clock() + self.settings.unresponsive_s

    def answered(self, host: str) -> None:
        if self.states.get(host) == "passed_over":
            self._set(host, "live")

    def failed(self, host: str) -> None:
        self._set(host, "failed")
        failed = [h for h, s in self.states.items() if s == "failed"]
        for old in failed[:max(0, len(failed) - self.settings.max_hosts)]:
            self._set(old, None)
