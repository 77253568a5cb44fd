"""services.orchestrator.jobs: a job's lifecycle, table-driven: every listed transition, and none else."""

from __future__ import annotations

from itertools import product
from typing import get_args

import pytest

from services.orchestrator.jobs import TRANSITIONS, JobEvent, JobState, JobTransitionError, next_state

EXPECTED = {  # (from, event) -> to: the module's table, written out
    ("queued", "arm"): "waiting for a tick boundary",
    ("queued", "train"): "training",
    ("waiting for a tick boundary", "train"): "training",
    ("queued", "skip"): "skipped",
    ("waiting for a tick boundary", "skip"): "skipped",
    ("training", "sync"): "synced",
    ("queued", "fail"): "failed",
    ("waiting for a tick boundary", "fail"): "failed",
    ("training", "fail"): "failed",
    ("synced", "fail"): "failed",
    ("training", "undo"): "failed",
    ("synced", "undo"): "failed",
}


@pytest.mark.parametrize(("state", "event"), list(product(get_args(JobState), get_args(JobEvent))))
def test_every_state_and_event(state: str, event: str) -> None:
    if (state, event) in EXPECTED:
        assert next_state(state, event) == EXPECTED[state, event]
    else:
        with pytest.raises(JobTransitionError, match=f"is {state} cannot {event}"):
            next_state(state, event)


def test_the_ended_states_have_no_way_out_but_a_synced_jobs_failure() -> None:
    assert TRANSITIONS == EXPECTED
    assert not [e for (s, e) in TRANSITIONS if s in ("skipped", "failed")]
