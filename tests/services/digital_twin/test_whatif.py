"""services.digital_twin.whatif: the twin's what-if in a child process answers as the core's `what_if` does (bit
for bit, from the same Phi and seed), and one cancelled stops at once with the reason in its record."""

from __future__ import annotations

import dataclasses
import time

import pytest
import torch
from helpers import grid_scenario, snapshot_at

from proto.messages import WhatIfAsk
from services.digital_twin.whatif import WhatIfRunner
from twinloop.scenario import parse_scenario
from twinloop.whatif import WhatIf, what_if

torch.set_num_threads(1)
SEED = 11
WAIT_S = 120.0  # a child starts (torch, libsumo) and plays a few simulated seconds well within this


def _until_ended(runner: WhatIfRunner) -> None:
    deadline = time.monotonic() + WAIT_S
    while runner.running and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not runner.running, "the what-if did not end"


@pytest.mark.slow
def test_a_what_if_answers_in_its_own_process_as_the_core_does_and_a_cancelled_one_stops_at_once() -> None:
    data = grid_scenario(0.05, small_agent=True).model_dump()
    data["phases"][0]["vehicles"] = 5
    sc = parse_scenario(data)
    snap = snapshot_at(sc, 21, 20.0)
    runner = WhatIfRunner(sc, SEED, "d3qn")
    runner.start(WhatIfAsk(whatif_id="w0", change=WhatIf(horizon_s=3600.0)), snap)
    proc, t0 = runner._proc, time.monotonic()
    record = runner.cancel("cancelled")
    assert (record.state, record.error) == ("failed", "cancelled") and not proc.is_alive()
    assert time.monotonic() - t0 < 15.0  # terminated, not waited for
    change = WhatIf(rsus_out=[1], vehicles=2, cycles=1.5, horizon_s=12.0)
    started = runner.start(WhatIfAsk(whatif_id="w1", change=change, snapshot="latest"), snap)
    assert (started.state, started.snapshot_t, started.work_s) == ("running", snap.time_s, 12.0)
    _until_ended(runner)
    assert runner.record.state == "answered", runner.record.error
    expected = what_if(sc, snap, change, SEED)  # the core's answer
    assert runner.record.current.model_dump() == dataclasses.asdict(expected.current)
    assert runner.record.retrained is None and runner.record.progress_sim_s == 12.0
    assert runner.record.current.tasks > 0 and len(runner.record.current.rsu_load_cycles[0]) == sc.n_servers
