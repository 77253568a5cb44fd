"""services/pt_simulator/service.py without a bus: its settings and its control requests (the tick itself is the
core's: tests/core/test_tick.py; the PT on the bus: tests/services/test_stack.py)."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import pytest

from proto.messages import Control, Hold
from services.pt_simulator.service import PhysicalTwin, PtSettings, parse_args


def _pt() -> SimpleNamespace:
    return SimpleNamespace(holds=[], loop=SimpleNamespace(temperature=None),
                           svc=SimpleNamespace(stop=threading.Event()))


def test_settings_from_flags() -> None:
    s = PtSettings.from_args(parse_args(["--seed", "4", "--clock", "realtime", "--speed", "2", "--no-learning",
                                         "--backup-every", "30", "--min-hosts", "3"]))
    assert (s.seed, s.clock, s.speed, s.learning, s.backup_every_s, s.min_hosts) == (4, "realtime", 2.0, False, 30.0, 3)
    assert s.sides.host_s > s.sides.release_s > 0 and s.placement.host_wait_s > 0


def test_holds_are_kept_in_time_then_arming_order() -> None:
    pt = _pt()
    for t, hold in [(5.0, Hold(kind="sync", job_id="a")), (2.0, Hold(kind="scheduled")),
                    (5.0, Hold(kind="trigger", job_id="b"))]:
        assert not PhysicalTwin._apply_control(pt, Control(op="hold_at", t=t, hold=hold))
    assert [(t, h.kind) for t, h in pt.holds] == [(2.0, "scheduled"), (5.0, "sync"), (5.0, "trigger")]


def test_control_requests() -> None:
    pt = _pt()
    with pytest.raises(ValueError, match="needs t and hold"):
        PhysicalTwin._apply_control(pt, Control(op="hold_at", t=1.0))
    with pytest.raises(ValueError, match="needs value"):
        PhysicalTwin._apply_control(pt, Control(op="set_temperature"))
    assert pt.holds == [] and pt.loop.temperature is None  # a refused request changed nothing
    assert not PhysicalTwin._apply_control(pt, Control(op="set_temperature", value=0.1))
    assert pt.loop.temperature == 0.1
    assert PhysicalTwin._apply_control(pt, Control(op="resume"))
    assert not PhysicalTwin._apply_control(pt, Control(op="status"))
    assert PhysicalTwin._apply_control(pt, Control(op="stop")) and pt.svc.stop.is_set()
