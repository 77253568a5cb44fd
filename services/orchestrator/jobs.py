"""A twin job's lifecycle at the orchestrator, as a transition table: every change of a job's state is one of
these events, and any other is refused (`JobTransitionError`: a bug, never a quiet change).

| from | event | to | when |
|---|---|---|---|
| queued | arm | waiting for a tick boundary | a REST job's trigger hold is armed |
| queued, waiting for a tick boundary | train | training | its trigger: the twin snapshotted and trains |
| queued, waiting for a tick boundary | skip | skipped | its trigger, while the twin is busy with another job |
| training | sync | synced | the twin pushed the trained agents back |
| queued, waiting for a tick boundary, training, synced | fail | failed | a call failed, the deadline passed, the run ended, the orchestrator restarted, exploit after the sync failed |
| training, synced | undo | failed | the PT resumed from a checkpoint taken before the trigger (or a realtime sync) |
"""

from __future__ import annotations

from typing import Literal

JobState = Literal["queued", "waiting for a tick boundary", "training", "synced", "skipped", "failed"]
JobEvent = Literal["arm", "train", "skip", "sync", "fail", "undo"]

WAITING: tuple[JobState, ...] = ("queued", "waiting for a tick boundary")
TRANSITIONS: dict[tuple[JobState, JobEvent], JobState] = {
    ("queued", "arm"): "waiting for a tick boundary",
    **{(s, "train"): "training" for s in WAITING},
    **{(s, "skip"): "skipped" for s in WAITING},
    ("training", "sync"): "synced",
    **{(s, "fail"): "failed" for s in (*WAITING, "training", "synced")},
    ("training", "undo"): "failed",
    ("synced", "undo"): "failed",
}
OPEN: tuple[JobState, ...] = (*WAITING, "training")  # a job that has not ended


class JobTransitionError(ValueError):
    """An event the job's state has no transition for."""


def next_state(state: JobState, event: JobEvent) -> JobState:
    try:
        return TRANSITIONS[state, event]
    except KeyError:
        raise JobTransitionError(f"a job that is {state} cannot {event}") from None
