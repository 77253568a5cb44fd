"""Each RSU's health as the PT sees it, a transition table (`RsuHealth`); `sides.ZenohServers` does what it says.

| state | event | next | what the PT does |
|---|---|---|---|
| (none) | the run starts | restoring since now | gives the RSU its queue from the mirror (a fresh process answers nothing before) |
| serving | its token came back (a new process, or the router's return) | restarted | nothing yet: Zenoh's callback thread only records |
| restarted | a tick boundary or a hold (`due`) | restoring since now | restores it, once for all such RSUs after a router's return |
| serving | a request failed, or its reply is not the PT's mirror (counted) | restoring since now | restores it, then asks the request again |
| restoring since r | the restore confirmed | serving | |
| restoring since r | not confirmed, now - r <= restart_s | restoring since r | asks again 0.2 s later |
| restoring since r | not confirmed, now - r > restart_s | lost | the run ends incomplete (`RsuLost`) |
"""

from __future__ import annotations

import threading
from typing import Literal

RsuState = Literal["restoring", "serving", "restarted", "lost"]


class RsuHealth:
    """The states of the run's RSUs 0..n-1 (a token of any other name is not an RSU of this run)."""

    def __init__(self, n_servers: int, restart_s: float):
        self.restart_s = restart_s
        self.states: dict[int, RsuState] = dict.fromkeys(range(n_servers), "restoring")
        self.since: dict[int, float] = dict.fromkeys(range(n_servers), 0.0)
        self._lock = threading.Lock()  # token_back runs on Zenoh's callback thread

    def token_back(self, j: int) -> None:
        with self._lock:
            if self.states[j] == "serving":
                self.states[j] = "restarted"

    def due(self, now: float) -> list[int]:
        """The RSUs restarted since the last boundary, now restoring."""
        with self._lock:
            due = sorted(j for j, s in self.states.items() if s == "restarted")
            for j in due:
                self.states[j], self.since[j] = "restoring", now
        return due

    def restoring(self, j: int, now: float) -> None:
        """The PT restores RSU j from now: at the start, after a failed request or a reply that is not the PT's
        mirror, or for a restarted one (after `due`, its deadline counted again from a router that is there)."""
        with self._lock:
            if self.states[j] != "lost":
                self.states[j], self.since[j] = "restoring", now

    def confirmed(self, j: int) -> None:
        with self._lock:
            if self.states[j] == "restoring":
                self.states[j] = "serving"

    def unconfirmed(self, j: int, now: float) -> RsuState:
        """A restore attempt went unanswered; the state it leaves (lost past restart_s)."""
        with self._lock:
            if self.states[j] == "restoring" and now - self.since[j] > self.restart_s:
                self.states[j] = "lost"
            return self.states[j]
