"""The lease on the holds the orchestrator arms: it lasts while the orchestrator's controller renews it.

A hold the orchestrator armed (a scheduled trigger, a job's trigger or sync, a detection's boundary) waits for
its resume only while the lease holds: the orchestrator's controller renews it every `lease_renew_s` for
`lease_s` (`pt/control` `renew`); a status query, or any other request, extends nothing. A controller that dies
takes its process with it, so a dead or cut-off orchestrator holds the PT at most `lease_s` longer; the PT then
goes on by itself and the job fails where the orchestrator is. The run's start hold and a resumed PT's own hold
wait for the orchestrator whatever the lease (the run starts, and a resumed PT is taken up, only with it).

| state | event | next state |
|---|---|---|
| none (never renewed) | renew(s) | held until now + s |
| held until u | renew(s) | held until now + s |
| held until u | now >= u | lapsed |
| lapsed | renew(s) | held until now + s |
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from proto.messages import Hold

MAX_LEASE_S = 600.0  # the longest lease one renewal may ask for
LEASED_KINDS = frozenset({"scheduled", "trigger", "sync", "observe"})  # the holds the orchestrator arms


@dataclass
class HoldLease:
    until: float = -math.inf  # time.monotonic() the lease lapses at; -inf: never renewed

    def renew(self, now: float, lease_s: float) -> None:
        """The holder renewed its lease for lease_s from now (ValueError, and no change, past MAX_LEASE_S)."""
        if not 0 < lease_s <= MAX_LEASE_S:
            raise ValueError(f"a lease of {lease_s:g} s: it must be in (0, {MAX_LEASE_S:g}]")
        self.until = now + lease_s

    def ends(self, holds: list[Hold], now: float) -> str:
        """Why these holds end without their resume ("" while they wait): the lease on them has lapsed."""
        if not holds or not all(h.kind in LEASED_KINDS for h in holds):
            return ""
        if now < self.until:
            return ""
        if self.until == -math.inf:
            return "the orchestrator never renewed its lease"
        return f"the orchestrator's lease lapsed {now - self.until:.1f} s ago"
