"""What-if queries at the orchestrator: `POST /api/v1/whatif` asks the twin "what if this changed now?"
(twinloop.whatif) without holding or changing the physical side. One at a time: a question waits (queued) while a
twin job is open and starts once none is; a twin job that starts meanwhile preempts it at the twin
(services.digital_twin.whatif), so a what-if never delays a trigger or a sync. Its own thread asks and follows it
(`WhatIfDesk.run`), never the controller's.

A what-if's lifecycle, as a transition table (any other change is refused: `WhatIfTransitionError`):

| from | event | to | when |
|---|---|---|---|
| queued | start | running | no twin job is open: the twin took the question |
| running | answer | answered | the twin answered; its outcomes are fetched |
| running | preempt | preempted | a twin job started: the twin stopped it |
| queued, running | cancel | cancelled | POST /api/v1/whatif/{id}/cancel |
| queued, running | fail | failed | the twin refused or lost it, its deadline (whatif_deadline_s) passed, the run ended |
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable
from typing import Literal

from fastapi import APIRouter, Depends, HTTPException
from pydantic import BaseModel, Field

from proto.messages import SnapshotChoice, TwinStatus, WhatIfAsk, WhatIfOutcome, WhatIfRequest, WhatIfRun
from services.common import RemoteError
from services.orchestrator.views import Problem, ValidationProblem
from twinloop.scenario import Scenario
from twinloop.whatif import WhatIf, WhatIfError

log = logging.getLogger("twinloop.orchestrator")

WhatIfState = Literal["queued", "running", "answered", "preempted", "cancelled", "failed"]
WhatIfEvent = Literal["start", "answer", "preempt", "cancel", "fail"]
TRANSITIONS: dict[tuple[WhatIfState, WhatIfEvent], WhatIfState] = {
    ("queued", "start"): "running",
    ("running", "answer"): "answered",
    ("running", "preempt"): "preempted",
    **{(s, "cancel"): "cancelled" for s in ("queued", "running")},
    **{(s, "fail"): "failed" for s in ("queued", "running")},
}
OPEN: tuple[WhatIfState, ...] = ("queued", "running")
MAX_RECORDS = 100  # ended what-ifs kept (the newest), each with its outcomes


class WhatIfTransitionError(ValueError):
    """An event the what-if's state has no transition for."""


class WhatIfBusy(Exception):
    """A what-if is queued or running already: one at a time."""


class WhatIfQuestion(WhatIf):
    """POST /api/v1/whatif's body: the change, the horizon, and which Phi the twin answers from."""

    snapshot: SnapshotChoice = Field("fresh", description="fresh: Phi taken now, without a hold (its agents may be "
                                                          "a few ticks newer than its world); latest: the last twin "
                                                          "job's")


class OutcomeView(BaseModel):
    """One play of the horizon: the tasks' latency (null without a task) and each RSU's backlog over time."""

    tasks: int
    mean: float | None
    p90: float | None
    p99: float | None
    load_t_s: list[float] = Field(description="the simulated seconds after Phi of each backlog sample")
    rsu_load_cycles: list[list[float]] = Field(description="[sample][RSU]: each RSU's backlog (CPU cycles)")

    @classmethod
    def of(cls, out: WhatIfOutcome | None) -> OutcomeView | None:
        if out is None:
            return None
        finite = {k: v if math.isfinite(v) else None for k, v in (("mean", out.mean), ("p90", out.p90),
                                                                   ("p99", out.p99))}
        return cls(tasks=out.tasks, **finite, load_t_s=out.load_t_s, rsu_load_cycles=out.rsu_load_cycles)


class WhatIfView(BaseModel):
    whatif_id: str
    state: WhatIfState
    question: WhatIfQuestion
    asked_wall_s: float = Field(description="time.time() when it was asked")
    snapshot_t: float | None = Field(None, description="Phi's simulated time")
    work_s: float = Field(0.0, description="simulated seconds answering it plays (the horizon; with retrain, T_DT "
                                           "and the horizon again)")
    progress_sim_s: float = 0.0
    wall_s: float = Field(0.0, description="the twin's wall seconds on it")
    current: OutcomeView | None = Field(None, description="Phi's agents as they are")
    retrained: OutcomeView | None = Field(None, description="agents retrained in the changed world first")
    error: str = ""


class WhatIfAccepted(BaseModel):
    whatif_id: str
    state: WhatIfState


class WhatIfDesk:
    """The orchestrator's what-ifs: asked over REST, started and followed by `run`'s thread through the link."""

    def __init__(self, link, sc: Scenario, learning: bool, twin_free: Callable[[], bool],
                 vehicles_now: Callable[[], int | None], deadline_s: float, poll_s: float):
        self.link, self.sc, self.learning = link, sc, learning
        self.twin_free, self.vehicles_now = twin_free, vehicles_now
        self.deadline_s, self.poll_s = deadline_s, poll_s
        self.whatifs: dict[str, WhatIfView] = {}
        self.started_at: dict[str, float] = {}  # what-if -> time.monotonic() when the twin took it
        self.lock = threading.Lock()
        self.ended: str | None = None  # why no more what-ifs are taken (the run ended)

    # ---- REST's side ------------------------------------------------------------------------------
    def ask(self, question: WhatIfQuestion) -> WhatIfView:
        """Queue `question`; WhatIfError where it does not fit the run, WhatIfBusy while another is open, and
        nothing is queued either way."""
        if self.ended is not None:
            raise WhatIfError(f"{self.ended}: no more what-ifs")
        question.check(self.sc, self.vehicles_now())  # the twin checks the fleet again at its Phi
        with self.lock:
            if busy := next((w for w in self.whatifs.values() if w.state in OPEN), None):
                raise WhatIfBusy(f"what-if {busy.whatif_id} is {busy.state}: one at a time")
            view = WhatIfView(whatif_id=f"whatif-{uuid.uuid4().hex[:8]}", state="queued", question=question,
                              asked_wall_s=time.time())
            self.whatifs[view.whatif_id] = view
            for old in [w for w, v in self.whatifs.items() if v.state not in OPEN][:-MAX_RECORDS]:
                del self.whatifs[old]
        return view

    def view(self, whatif_id: str) -> WhatIfView | None:
        with self.lock:
            return self.whatifs.get(whatif_id)

    def views(self) -> list[WhatIfView]:
        with self.lock:
            return list(self.whatifs.values())

    def cancel(self, whatif_id: str) -> WhatIfView:
        """Stop an open what-if (a running one at the twin too); an ended one is left as it is."""
        view = self.view(whatif_id)
        if view is None:
            raise KeyError(whatif_id)
        if view.state == "running":
            self._tell_twin("whatif_cancel", whatif_id)
        if view.state in OPEN:
            self._move(whatif_id, "cancel")
        return self.view(whatif_id)

    # ---- its thread ---------------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        """Start and follow what-ifs until `stop`; a failing look is logged and tried again."""
        while not stop.wait(self.poll_s):
            try:
                self.step()
            except Exception:
                log.exception("what-if desk")

    def step(self) -> None:
        """One look: start the queued what-if once no twin job is open; follow the running one."""
        open_ = next((w for w in self.views() if w.state in OPEN), None)
        if open_ is None:
            return
        if open_.state == "queued":
            if self.twin_free():
                self._start(open_)
            return
        self._follow(open_)

    def _start(self, view: WhatIfView) -> None:
        ask = WhatIfAsk(whatif_id=view.whatif_id, change=WhatIf(**view.question.model_dump(exclude={"snapshot"})),
                        snapshot=view.question.snapshot, learning=self.learning)
        try:
            run = self.link.twin("whatif", ask, WhatIfRun)
        except RemoteError as exc:
            self._move(view.whatif_id, "fail", error=f"the twin refused it: {exc}")
            return
        self.started_at[view.whatif_id] = time.monotonic()
        self._move(view.whatif_id, "start", **self._progress(run))

    def _follow(self, view: WhatIfView) -> None:
        run = self.link.twin("status", None, TwinStatus).whatif
        if run is None or run.whatif_id != view.whatif_id:
            self._move(view.whatif_id, "fail", error="the twin no longer knows it (it restarted)")
        elif run.state == "answered":
            whole = self.link.twin("whatif_result", WhatIfRequest(whatif_id=view.whatif_id), WhatIfRun)
            self._move(view.whatif_id, "answer", **self._progress(whole), current=OutcomeView.of(whole.current),
                       retrained=OutcomeView.of(whole.retrained))
        elif run.state in ("preempted", "failed"):
            self._move(view.whatif_id, "preempt" if run.state == "preempted" else "fail", **self._progress(run),
                       error=run.error)
        elif time.monotonic() - self.started_at.get(view.whatif_id, math.inf) > self.deadline_s:
            self._tell_twin("whatif_cancel", view.whatif_id)
            self._move(view.whatif_id, "fail", error=f"it passed its deadline ({self.deadline_s:g} s): stopped")
        else:
            self._update(view.whatif_id, **self._progress(run))

    def end(self, why: str) -> None:
        """The run ended: an open what-if fails with `why` (a running one is stopped at the twin); no more are
        taken."""
        self.ended = why
        for view in self.views():
            if view.state == "running":
                self._tell_twin("whatif_cancel", view.whatif_id)
            if view.state in OPEN:
                self._move(view.whatif_id, "fail", error=why)

    # ---- records -------------------------------------------------------------------------------------
    @staticmethod
    def _progress(run: WhatIfRun) -> dict:
        return {"snapshot_t": run.snapshot_t, "work_s": run.work_s, "progress_sim_s": run.progress_sim_s,
                "wall_s": run.wall_s}

    def _tell_twin(self, op: str, whatif_id: str) -> None:
        try:
            self.link.twin(op, WhatIfRequest(whatif_id=whatif_id), WhatIfRun)
        except RemoteError as exc:
            log.warning("the twin did not %s what-if %s: %s", op, whatif_id, exc)

    def _update(self, whatif_id: str, **changes) -> None:
        with self.lock:
            self.whatifs[whatif_id] = self.whatifs[whatif_id].model_copy(update=changes)

    def _move(self, whatif_id: str, event: WhatIfEvent, **changes) -> None:
        with self.lock:
            current = self.whatifs[whatif_id]
            try:
                state = TRANSITIONS[current.state, event]
            except KeyError:
                raise WhatIfTransitionError(f"a what-if that is {current.state} cannot {event}") from None
            self.whatifs[whatif_id] = current.model_copy(update={**changes, "state": state})
        if state not in OPEN:
            self.started_at.pop(whatif_id, None)
            log.info("what-if %s: %s%s", whatif_id, state, f" ({changes['error']})" if changes.get("error") else "")


def routes(desk: WhatIfDesk, require_token: Callable) -> APIRouter:
    """POST /api/v1/whatif (token) asks; GET /api/v1/whatif/{id} reads one, POST .../cancel (token) stops it; GET
    /api/v1/whatifs lists them. One method per path: a request of another method gets 405 naming the right one."""
    router = APIRouter(prefix="/api/v1", tags=["what-if"])
    token = [Depends(require_token)]
    missing = {404: {"model": Problem, "description": "no such what-if"}}
    unauthorised = {401: {"model": Problem, "description": "a REST token is set and the request does not carry it"}}

    @router.post("/whatif", status_code=202, dependencies=token, responses={
        400: {"model": Problem, "description": "the body is not JSON"},
        **unauthorised,
        409: {"model": Problem, "description": "a what-if is queued or running already; the change does not fit the "
                                               "run as it is (an RSU it does not have, a fleet below one vehicle); "
                                               "the run has ended"},
        422: {"model": ValidationProblem, "description": "a field out of range (a horizon past its bound, a "
                                                         "rate not in (0, 1e12] Hz) or an unknown field"}})
    def ask(question: WhatIfQuestion) -> WhatIfAccepted:
        """Ask the twin what the physical side would see if this changed now; it answers without holding or
        changing the physical side (GET /api/v1/whatif/{id} for its progress and answer)."""
        try:
            view = desk.ask(question)
        except (WhatIfError, WhatIfBusy) as exc:
            raise HTTPException(409, str(exc)) from None
        return WhatIfAccepted(whatif_id=view.whatif_id, state=view.state)

    @router.get("/whatifs")
    def listed() -> list[WhatIfView]:
        """Every what-if kept (the last MAX_RECORDS ended ones and the open one), oldest first."""
        return desk.views()


    @router.get("/whatif/{whatif_id}", responses=missing)
    def one(whatif_id: str) -> WhatIfView:
        if (view := desk.view(whatif_id)) is None:
            raise HTTPException(404, f"no what-if {whatif_id!r}")
        return view

    @router.post("/whatif/{whatif_id}/cancel", dependencies=token, responses={**missing, **unauthorised})
    def cancel(whatif_id: str) -> WhatIfView:
        """Stop an open what-if; an ended one is returned as it is."""
        try:
            return desk.cancel(whatif_id)
        except KeyError:
            raise HTTPException(404, f"no what-if {whatif_id!r}") from None

    return router
