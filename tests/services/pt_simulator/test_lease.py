"""services.pt_simulator.lease: the lease's transition table, and which holds it ends."""

from __future__ import annotations

import math

import pytest

from proto.messages import Hold
from services.pt_simulator.lease import LEASED_KINDS, MAX_LEASE_S, HoldLease

TRIGGER, SYNC, OBSERVE = Hold(kind="trigger", job_id="j"), Hold(kind="sync", job_id="j"), Hold(kind="observe")
START, RESUME, SCHEDULED = Hold(kind="start"), Hold(kind="resume"), Hold(kind="scheduled")


@pytest.mark.parametrize(("until", "event", "now", "expected_until", "ends"), [
    (-math.inf, ("renew", 30.0), 100.0, 130.0, ""),  # none -> held until now + s
    (130.0, ("renew", 30.0), 110.0, 140.0, ""),  # held -> renewed from now
    (130.0, ("renew", 5.0), 110.0, 115.0, ""),  # a shorter lease is the holder's to ask for
    (130.0, ("wait", None), 129.9, 130.0, ""),  # still held
    (130.0, ("wait", None), 130.0, 130.0, "the orchestrator's lease lapsed 0.0 s ago"),  # held -> lapsed
    (130.0, ("wait", None), 200.0, 130.0, "the orchestrator's lease lapsed 70.0 s ago"),
    (130.0, ("renew", 30.0), 200.0, 230.0, ""),  # lapsed -> held again
    (-math.inf, ("wait", None), 100.0, -math.inf, "the orchestrator never renewed its lease"),
])  # fmt: skip
def test_the_lease_transitions(until: float, event: tuple, now: float, expected_until: float, ends: str) -> None:
    lease = HoldLease(until)
    if event[0] == "renew":
        lease.renew(now, event[1])
    assert lease.until == expected_until
    assert lease.ends([TRIGGER], now) == ends


def test_a_renewal_out_of_bounds_changes_nothing() -> None:
    lease = HoldLease(130.0)
    for bad in (0.0, -1.0, MAX_LEASE_S + 1, math.inf):
        with pytest.raises(ValueError, match="a lease of"):
            lease.renew(100.0, bad)
    assert lease.until == 130.0


def test_only_the_holds_the_orchestrator_arms_end_with_the_lease() -> None:
    lapsed = HoldLease(0.0)
    assert {"scheduled", "trigger", "sync", "observe"} == LEASED_KINDS
    for holds in ([TRIGGER], [SYNC, TRIGGER], [OBSERVE], [SCHEDULED]):
        assert lapsed.ends(holds, 1.0)
    for holds in ([START], [RESUME], [START, TRIGGER], []):  # the run starts, and a resumed PT is taken up, only with it
        assert lapsed.ends(holds, 1.0) == ""
