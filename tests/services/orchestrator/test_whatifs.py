"""services.orchestrator.whatifs without Zenoh: the what-if desk against a fake twin (its transitions, one at a
time, waiting for an open job, preempted, cancelled, past its deadline, the run's end) and its REST routes."""

from __future__ import annotations

import math

import pytest
from fastapi import FastAPI, Header, HTTPException
from fastapi.testclient import TestClient

from proto.messages import TwinStatus, WhatIfAsk, WhatIfOutcome, WhatIfRequest, WhatIfRun
from services.common import RemoteError
from services.orchestrator.whatifs import (
    TRANSITIONS,
    WhatIfBusy,
    WhatIfDesk,
    WhatIfQuestion,
    WhatIfTransitionError,
    WhatIfView,
    routes,
)
from twinloop.scenario import Scenario, load_scenario
from twinloop.whatif import MAX_HORIZON_S, WhatIfError

OUTCOME = WhatIfOutcome(tasks=3, mean=0.5, p90=0.8, p99=float("nan"), load_t_s=[0.0, 10.0],
                        rsu_load_cycles=[[0.0] * 16, [1e9] * 16])


class FakeTwin:
    """The twin's what-if queryables: asks recorded, its record set by the test."""

    def __init__(self) -> None:
        self.asked: list[WhatIfAsk] = []
        self.record: WhatIfRun | None = None
        self.cancels: list[str] = []
        self.refuse: str | None = None

    def twin(self, op: str, msg, reply):
        if op == "whatif":
            if self.refuse:
                raise RemoteError(self.refuse)
            self.asked.append(msg)
            self.record = WhatIfRun(whatif_id=msg.whatif_id, state="running", snapshot=msg.snapshot, snapshot_t=42.0,
                                    work_s=msg.change.work_s(500.0))
            return self.record
        if op == "status":
            return TwinStatus(busy=False, jobs=[], whatif=self.record and self.record.model_copy(
                update={"current": None, "retrained": None}))
        assert isinstance(msg, WhatIfRequest)
        if op == "whatif_cancel":
            self.cancels.append(msg.whatif_id)
            self.record = self.record.model_copy(update={"state": "failed", "error": "cancelled"})
        return self.record

    def progress(self, **changes) -> None:
        self.record = self.record.model_copy(update=changes)


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return load_scenario("reference").scaled(0.02)


def _desk(sc: Scenario, free: bool = True, vehicles: int | None = 10, deadline_s: float = 60.0):
    twin, state = FakeTwin(), {"free": free}
    desk = WhatIfDesk(twin, sc, learning=True, twin_free=lambda: state["free"], vehicles_now=lambda: vehicles,
                      deadline_s=deadline_s, poll_s=0.01)
    return desk, twin, state


def test_every_transition_is_named_and_an_ended_what_if_takes_none() -> None:
    assert {to for to in TRANSITIONS.values()} == {"running", "answered", "preempted", "cancelled", "failed"}
    desk, _, _ = _desk(load_scenario("reference").scaled(0.02))
    view = desk.ask(WhatIfQuestion(horizon_s=10))
    desk._move(view.whatif_id, "cancel")
    with pytest.raises(WhatIfTransitionError, match="cancelled cannot start"):
        desk._move(view.whatif_id, "start")


def test_a_what_if_waits_for_the_open_job_runs_reports_progress_and_is_answered(sc) -> None:
    desk, twin, state = _desk(sc, free=False)
    view = desk.ask(WhatIfQuestion(rsus_out=[3, 7], horizon_s=100, retrain=True, snapshot="latest"))
    desk.step()
    assert twin.asked == [] and desk.view(view.whatif_id).state == "queued"  # a twin job is open: it waits
    state["free"] = True
    desk.step()
    (ask,) = twin.asked
    assert (ask.change.rsus_out, ask.snapshot, ask.learning, ask.change.work_s(500.0)) == ([3, 7], "latest", True, 700)
    twin.progress(progress_sim_s=350.0)
    desk.step()
    running = desk.view(view.whatif_id)
    assert (running.state, running.snapshot_t, running.progress_sim_s, running.work_s) == ("running", 42.0, 350, 700)
    twin.progress(state="answered", progress_sim_s=700.0, current=OUTCOME, retrained=OUTCOME)
    desk.step()
    done = desk.view(view.whatif_id)
    assert done.state == "answered" and done.current.tasks == 3 and done.current.p99 is None  # NaN: null in JSON
    assert done.retrained.rsu_load_cycles[1] == [1e9] * 16


def test_one_at_a_time_and_bad_changes_queue_nothing(sc) -> None:
    desk, _, _ = _desk(sc, vehicles=10)
    with pytest.raises(WhatIfError, match=r"RSU\(s\) \[16\] do not exist"):
        desk.ask(WhatIfQuestion(rsus_out=[16], horizon_s=10))
    with pytest.raises(WhatIfError, match="leaves none of the 10"):
        desk.ask(WhatIfQuestion(vehicles=-10, horizon_s=10))
    assert desk.views() == []
    first = desk.ask(WhatIfQuestion(horizon_s=10))
    with pytest.raises(WhatIfBusy, match=f"{first.whatif_id} is queued"):
        desk.ask(WhatIfQuestion(horizon_s=10))
    assert [v.whatif_id for v in desk.views()] == [first.whatif_id]


def test_a_job_that_starts_preempts_the_what_if_and_the_next_one_may_be_asked(sc) -> None:
    desk, twin, _ = _desk(sc)
    view = desk.ask(WhatIfQuestion(horizon_s=10))
    desk.step()
    twin.progress(state="preempted", error="preempted: twin job scheduled-1 started")
    desk.step()
    assert desk.view(view.whatif_id).state == "preempted"
    assert desk.ask(WhatIfQuestion(horizon_s=10)).state == "queued"


def test_a_refused_a_lost_and_a_late_what_if_fail_with_the_reason(sc) -> None:
    desk, twin, _ = _desk(sc, deadline_s=0.0)
    twin.refuse = "the twin has no snapshot yet"
    refused = desk.ask(WhatIfQuestion(horizon_s=10, snapshot="latest"))
    desk.step()
    assert desk.view(refused.whatif_id).error == "the twin refused it: the twin has no snapshot yet"
    twin.refuse = None
    late = desk.ask(WhatIfQuestion(horizon_s=10))
    desk.step()
    desk.step()  # running, past a deadline of 0 s: stopped at the twin
    assert desk.view(late.whatif_id).state == "failed" and twin.cancels == [late.whatif_id]
    lost = desk.ask(WhatIfQuestion(horizon_s=10))
    desk.step()
    twin.record = None  # a restarted twin
    desk.step()
    assert desk.view(lost.whatif_id).error == "the twin no longer knows it (it restarted)"


def test_cancel_stops_it_at_the_twin_and_the_runs_end_fails_it_and_refuses_more(sc) -> None:
    desk, twin, _ = _desk(sc)
    view = desk.ask(WhatIfQuestion(horizon_s=10))
    desk.step()
    assert desk.cancel(view.whatif_id).state == "cancelled" and twin.cancels == [view.whatif_id]
    assert desk.cancel(view.whatif_id).state == "cancelled"  # ended: as it is
    second = desk.ask(WhatIfQuestion(horizon_s=10))
    desk.step()
    desk.end("the run ended")
    assert desk.view(second.whatif_id).error == "the run ended" and twin.cancels[-1] == second.whatif_id
    with pytest.raises(WhatIfError, match="the run ended: no more what-ifs"):
        desk.ask(WhatIfQuestion(horizon_s=10))


@pytest.fixture
def api(sc):
    desk, twin, _ = _desk(sc)
    token = "s3cret"

    def require_token(authorization: str | None = Header(None)) -> None:  # the orchestrator's, as a header check
        if authorization != f"Bearer {token}":
            raise HTTPException(401, "this route needs the deployment's REST token")

    app = FastAPI()
    app.include_router(routes(desk, require_token))
    return desk, twin, TestClient(app), {"Authorization": f"Bearer {token}"}


def test_the_rest_routes_ask_read_and_cancel_and_refuse_with_the_reason(api) -> None:
    desk, twin, client, auth = api
    assert client.post("/api/v1/whatif", json={"horizon_s": 10}).status_code == 401
    bad = [({"rsus_out": [99], "horizon_s": 10}, 409, "do not exist"),
           ({"vehicles": -10, "horizon_s": 10}, 409, "leaves none of the 10"),
           ({"horizon_s": MAX_HORIZON_S + 1}, 422, "less than or equal"),
           ({"rsu_rate_hz": {"2": -1.0}, "horizon_s": 10}, 422, "greater than 0"),
           ({"vehicles": -5000, "horizon_s": 10}, 422, "greater than or equal"),
           ({"horizon_s": 10, "rsus": [1]}, 422, "Extra inputs")]
    for body, code, why in bad:
        r = client.post("/api/v1/whatif", json=body, headers=auth)
        assert r.status_code == code and why in str(r.json()["detail"]), (body, r.json())
    assert desk.views() == []  # nothing queued
    r = client.post("/api/v1/whatif", json={"rsus_out": [3, 7], "rsu_rate_hz": {"2": 1e9}, "horizon_s": 30},
                    headers=auth)
    assert r.status_code == 202 and r.json()["state"] == "queued"
    whatif_id = r.json()["whatif_id"]
    assert client.post("/api/v1/whatif", json={"horizon_s": 10}, headers=auth).status_code == 409
    desk.step()
    assert twin.asked[0].change.rsu_rate_hz == {2: 1e9}
    twin.progress(state="answered", current=OUTCOME)
    desk.step()
    view = WhatIfView.model_validate(client.get(f"/api/v1/whatif/{whatif_id}").json())
    assert view.state == "answered" and view.current.mean == 0.5 and math.isclose(view.current.p90, 0.8)
    assert [v["whatif_id"] for v in client.get("/api/v1/whatifs").json()] == [whatif_id]
    assert client.get("/api/v1/whatif/nope").status_code == 404
    assert client.post(f"/api/v1/whatif/{whatif_id}/cancel").status_code == 401
    assert client.post(f"/api/v1/whatif/{whatif_id}/cancel", headers=auth).json()["state"] == "answered"
    assert client.post("/api/v1/whatif/nope/cancel", headers=auth).status_code == 404
