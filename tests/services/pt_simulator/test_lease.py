"""services.pt_simulator.lease: one holder's lease as a transition table, whose holds it keeps, and its bounds."""

from __future__ import annotations

import math

import pytest

from proto.messages import Hold
from services.pt_simulator.lease import LEASED_KINDS, MAX_HOLDERS, MAX_LEASE_S, HoldLease

TRIGGER, SYNC = Hold(kind="trigger", hold_id="o1.1", job_id="j"), Hold(kind="sync", hold_id="o1.2", job_id="j")
OBSERVE, SCHEDULED = Hold(kind="observe", hold_id="o1.3"), Hold(kind="scheduled", hold_id="o1.4")
START, RESUME = Hold(kind="start", hold_id="pt.start0"), Hold(kind="resume", hold_id="pt.resume1")
OTHERS = Hold(kind="trigger", hold_id="o2.1", job_id="k")  # another orchestrator process's


@pytest.mark.parametrize(("until", "event", "now", "expected_until", "ends"), [
    (None, ("renew", 30.0), 100.0, 130.0, ""),  # none -> held until now + s
    (130.0, ("renew", 30.0), 110.0, 140.0, ""),  # held -> renewed from now
    (130.0, ("renew", 5.0), 110.0, 115.0, ""),  # a shorter lease is the holder's to ask for
    (130.0, ("wait", None), 129.9, 130.0, ""),  # still held
    (130.0, ("wait", None), 130.0, 130.0, "the lease of their holder (o1) lapsed 0.0 s ago"),  # held -> lapsed
    (130.0, ("wait", None), 200.0, 130.0, "the lease of their holder (o1) lapsed 70.0 s ago"),
    (130.0, ("renew", 30.0), 200.0, 230.0, ""),  # lapsed -> held again
    (None, ("wait", None), 100.0, None, "their holder (o1) never renewed its lease"),
])  # fmt: skip
def test_the_lease_transitions(until: float | None, event: tuple, now: float, expected_until: float | None,
                               ends: str) -> None:
    lease = HoldLease()
    if until is not None:
        lease.until["o1"] = until
    if event[0] == "renew":
        lease.renew("o1", now, event[1])
    assert lease.until.get("o1") == expected_until
    assert lease.ends([TRIGGER], now) == ends


def test_only_the_holders_renewals_keep_its_holds() -> None:
    """A restarted orchestrator is another holder: its renewals keep its own holds, never its predecessor's."""
    lease = HoldLease()
    lease.renew("o2", 100.0, 30.0)
    assert lease.ends([TRIGGER], 110.0) == "their holder (o1) never renewed its lease"
    assert lease.ends([OTHERS], 110.0) == ""
    lease.renew("o1", 100.0, 5.0)
    assert lease.ends([TRIGGER, OTHERS], 110.0) == ""  # a boundary both hold at waits while either's lease holds
    assert lease.ends([TRIGGER, OTHERS], 130.0).startswith("the lease of their holder (o1, o2) lapsed")


def test_a_renewal_out_of_bounds_changes_nothing() -> None:
    lease = HoldLease()
    lease.renew("o1", 100.0, 30.0)
    for holder, bad in (("o1", 0.0), ("o1", -1.0), ("o1", MAX_LEASE_S + 1), ("o1", math.inf), ("pt", 30.0)):
        with pytest.raises(ValueError):
            lease.renew(holder, 100.0, bad)
    assert dict(lease.until) == {"o1": 130.0}


def test_holders_are_capped_and_the_oldest_forgotten_first() -> None:
    lease = HoldLease()
    for i in range(MAX_HOLDERS + 5):
        lease.renew(f"h{i}", float(i), 30.0)
    assert len(lease.until) == MAX_HOLDERS and "h0" not in lease.until and f"h{MAX_HOLDERS + 4}" in lease.until


def test_only_the_holds_an_orchestrator_arms_end_with_the_lease() -> None:
    lapsed = HoldLease()
    assert {"scheduled", "trigger", "sync", "observe"} == LEASED_KINDS
    for holds in ([TRIGGER], [SYNC, TRIGGER], [OBSERVE], [SCHEDULED]):
        assert lapsed.ends(holds, 1.0)
    for holds in ([START], [RESUME], [START, TRIGGER], []):  # the run starts, and a resumed PT is taken up, only with it
        assert lapsed.ends(holds, 1.0) == ""
