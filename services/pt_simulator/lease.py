"""The leases on the holds an orchestrator arms: a hold lasts while its holder renews it.

Every hold has an id that names its holder (`<holder>.<n>`, proto.messages.Hold): one orchestrator process, so a
restarted orchestrator is another holder. A hold an orchestrator armed (a scheduled trigger, a job's trigger or
sync, a detection's boundary) waits for its resume only while its holder's lease holds: the holder's controller
renews it every `lease_renew_s` for `lease_s` (`pt/control` `renew`, naming the holder); a status query, a
renewal by another holder, or any other request extends nothing. A controller that dies takes its process with
it, so a dead or cut-off orchestrator holds the PT at most `lease_s` longer, and its successor's renewals cannot
keep its holds; the PT then goes on by itself and the job fails where the orchestrator is. The run's start hold
and a resumed PT's own hold (holder `pt`) wait for an orchestrator whatever the lease (the run starts, and a
resumed PT is taken up, only with one). Holders are capped (MAX_HOLDERS): the oldest lease is forgotten first.

One holder's lease:

| state | event | next state |
|---|---|---|
| none (never renewed) | renew(s) | held until now + s |
| held until u | renew(s) | held until now + s |
| held until u | now >= u | lapsed |
| lapsed | renew(s) | held until now + s |
"""

from __future__ import annotations

import math
from collections import OrderedDict

from proto.messages import Hold

MAX_LEASE_S = 600.0  # the longest lease one renewal may ask for
MAX_HOLDERS = 64  # leases kept at once: a restarted orchestrator is a new holder, and any may renew
PT_HOLDER = "pt"  # the PT's own holds (start, resume): no lease ends them
LEASED_KINDS = frozenset({"scheduled", "trigger", "sync", "observe"})  # the holds an orchestrator arms


class HoldLease:
    def __init__(self) -> None:
        self.until: OrderedDict[str, float] = OrderedDict()  # holder -> time.monotonic() its lease lapses at

    def renew(self, holder: str, now: float, lease_s: float) -> None:
        """The holder renewed its lease for lease_s from now (ValueError, and no change, past MAX_LEASE_S or for the
        PT's own holds)."""
        if not 0 < lease_s <= MAX_LEASE_S:
            raise ValueError(f"a lease of {lease_s:g} s: it must be in (0, {MAX_LEASE_S:g}]")
        if holder == PT_HOLDER:
            raise ValueError("the PT's own holds have no lease")
        self.until[holder] = now + lease_s
        self.until.move_to_end(holder)
        while len(self.until) > MAX_HOLDERS:
            self.until.popitem(last=False)

    def ends(self, holds: list[Hold], now: float) -> str:
        """Why these holds end without their resume ("" while they wait): every holder's lease on them lapsed."""
        if not holds or not all(h.kind in LEASED_KINDS for h in holds):
            return ""
        holders = sorted({h.holder for h in holds})
        untils = [self.until.get(holder, -math.inf) for holder in holders]
        if now < max(untils):
            return ""
        if max(untils) == -math.inf:
            return f"their holder ({', '.join(holders)}) never renewed its lease"
        return f"the lease of their holder ({', '.join(holders)}) lapsed {now - max(untils):.1f} s ago"
