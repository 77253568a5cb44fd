"""services.orchestrator.dashboard: the road network, a live run's monitor and the state it gives, a finished
run's state from its outputs alone, the routes (through the orchestrator's app, and on their own for the
stream), the state cache and `twinloop view`."""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from proto import Keys, RejectCounter, encode
from proto.messages import FleetPositions, RunInfo, TaskMetric, TickMetrics, TwinJob
from services.orchestrator import dashboard
from services.orchestrator.dashboard import (
    PLOTLY_JS,
    CachedState,
    CountersView,
    DashboardSettings,
    DashboardState,
    EventMark,
    LiveMonitor,
    RoadNetwork,
    finished_state,
    realised_means,
    road_network,
)
from services.orchestrator.ledger import LedgerView
from services.orchestrator.service import Orchestrator, OrchestratorSettings, make_app
from services.orchestrator.views import JobView
from twinloop import cli, report
from twinloop.manifest import ServicesRecord, one_run
from twinloop.methods import parse_method
from twinloop.records import RunRecords, TaskRecord
from twinloop.scenario import Scenario, load_scenario, with_overrides

SEED = 3


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return load_scenario("reference").scaled(0.02)  # warmup 0-10 s, phase1 10-30, phase2 30-50, phase3 50-70


class _Link:
    """What the orchestrator's constructor and the dashboard use of a link: its keys and reject counter
    (tests/ has no __init__.py: test_service's FakeLink is not importable; the dashboard calls no PT or
    twin)."""

    def __init__(self) -> None:
        self.keys = Keys("unit")
        self.rejects = RejectCounter("fake")


def _orch(sc: Scenario) -> tuple[Orchestrator, _Link]:
    link = _Link()
    info = RunInfo(deployment="unit", run_id="run-1", scenario=sc.model_dump(mode="json"), seed=SEED,
                   clock="lockstep")
    return Orchestrator(link, info, OrchestratorSettings(method="online")), link


def _task(t: float, vehicle: str, task_id: int, action: int, latency: float, phase: int) -> TaskMetric:
    return TaskMetric(sim_time=t, vehicle=vehicle, task_id=task_id, template=0, demand_cycles=1e9,
                      data_bits=1e6, action=action, latency_s=latency, phase=phase)


def _record(t: float, vehicle: str, task_id: int, action: int, latency: float, phase: int) -> TaskRecord:
    return TaskRecord(sim_time=t, vehicle=vehicle, task_id=task_id, template=0, demand_cycles=1e9,
                      data_bits=1e6, action=action, latency_s=latency, phase=phase)


def _metrics(tick: int, tasks: list[TaskMetric], loads: list[float], rates: list[float] | None = None,
             **kw) -> TickMetrics:
    return TickMetrics(run_id="run-1", tick=tick, t=tick / 2, tasks=tasks, generated_total=100,
                       server_rate_hz=rates or [1e9] * 16, vehicles=len(tasks), server_load_cycles=loads,
                       **kw)


def _state(monitor: LiveMonitor, jobs: list[JobView] | None = None, busy: str | None = None
           ) -> DashboardState:
    return monitor.state("manual", "d3qn (manual)", SEED, jobs or [], busy, [], CountersView(), done=False,
                         incomplete=None)


# ---- the road network ---------------------------------------------------------------------------
def test_the_road_network_has_one_polyline_per_street_inside_its_bounds_and_the_scenarios_rsus(sc) -> None:
    net = road_network(sc)
    grid = sc.mobility.network
    # a grid of n x n junctions: n (n - 1) street segments per axis, each one edge per direction
    assert len(net.edges) == 4 * grid.grid_number * (grid.grid_number - 1)
    assert all(len(edge) >= 2 for edge in net.edges)
    xmin, ymin, xmax, ymax = net.bounds
    span = (grid.grid_number - 1) * grid.grid_length_m
    assert xmin <= 0.0 and ymin <= 0.0 and xmax >= span and ymax >= span  # the whole grid
    assert all(xmin <= x <= xmax and ymin <= y <= ymax for edge in net.edges for x, y in edge)
    assert net.rsus == [[s.x, s.y] for s in sc.servers] and len(net.rsus) == sc.n_servers
    assert all(xmin <= x <= xmax and ymin <= y <= ymax for x, y in net.rsus)


def test_the_maps_bounds_take_in_an_rsu_off_the_roads(sc) -> None:
    far = with_overrides(sc, {"servers.0.x": 5000.0, "servers.1.y": -700.0})
    net = road_network(far)
    assert net.bounds[2] == 5000.0 and net.bounds[1] == -700.0  # the map is not cropped to the streets
    assert net.rsus[:2] == [[5000.0, far.servers[0].y], [far.servers[1].x, -700.0]]
    assert len(net.edges) == len(road_network(sc).edges)


# ---- a live run ---------------------------------------------------------------------------------
def test_a_monitor_before_any_tick_shows_the_scenarios_rsus_and_its_recorded_tasks(sc) -> None:
    recorded = [_record(1.0, "veh0001", 0, 2, 0.4, 0), _record(2.0, "veh0002", 1, 0, math.nan, 0)]
    state = _state(LiveMonitor(sc, recorded))
    assert (state.live, state.tick, state.t, state.phase, state.fleet) == (True, 0, 0.0, "warmup", None)
    assert state.hosts == {}
    assert [(r.backlog_cycles, r.rate_hz, r.up) for r in state.rsus] == [(None, s.rate_hz, None)
                                                                         for s in sc.servers]
    assert [r.n for r in state.phase_rows] == [1, 0, 0, 0] and state.phase_rows[0].n_nonfinite == 1
    assert state.phase_rows[0].mean == 0.4 and state.phase_rows[1].mean is None  # null, not NaN, in the JSON
    assert sum(state.latency[0].n) == 1  # the NaN latency is not in the chart


def test_the_monitor_shows_the_newest_tick_and_fleet_each_vehicles_last_action_rsus_and_the_twin(sc) -> None:
    recorded = [_record(1.0, "veh0001", 0, 2, 0.4, 0), _record(2.0, "veh0002", 1, 0, math.nan, 0)]
    monitor = LiveMonitor(sc, recorded)
    rates = [s.rate_hz for s in sc.servers]
    rates[2] = rates[2] / 4  # RSU 2 degraded
    loads = [1e8 * j for j in range(sc.n_servers)]
    tasks = [_task(15.0, "veh0001", 5, 3, 0.2, 1), _task(15.0, "veh0003", 6, 1, 0.6, 1)]
    monitor.observe_tick(_metrics(30, tasks, loads, rates=rates, vehicles_per_host={"host0": 2, "host1": 1}))
    # an older tick, arriving late: its task counts, but the servers and hosts stay the newer tick's
    monitor.observe_tick(_metrics(20, [_task(10.0, "veh0004", 4, 0, 0.1, 1)], [7.0] * sc.n_servers,
                                  vehicles_per_host={"host9": 5}))
    fleet = FleetPositions(run_id="run-1", tick=30, t=15.0,
                           vehicles=["veh0001", "veh0002", "veh0003", "veh0009"], x=[10.0, 20.0, 30.0, 40.0],
                           y=[1.0, 2.0, 3.0, 4.0])
    monitor.observe_fleet(fleet)
    older = FleetPositions(run_id="run-1", tick=29, t=14.5, vehicles=["veh0001"], x=[0.0], y=[0.0])
    monitor.observe_fleet(older)
    monitor.observe_rsu(3, False)
    monitor.observe_rsu(4, True)
    monitor.observe_rsu(sc.n_servers, True)  # no such RSU: ignored
    monitor.observe_twin(TwinJob(job_id="rest-1", state="training", progress_sim_s=12.5))
    job = JobView(job_id="rest-1", source="rest", reason="test", state="training")
    other = JobView(job_id="rest-0", source="rest", reason="earlier", state="synced")
    state = _state(monitor, [other, job], busy="rest-1")

    assert (state.tick, state.t, state.phase, state.hosts) == (30, 15.0, "phase1", {"host0": 2, "host1": 1})
    assert state.fleet is not None and (state.fleet.tick, state.fleet.vehicles) == (30, fleet.vehicles)
    assert (state.fleet.x, state.fleet.y) == (fleet.x, fleet.y)
    assert state.fleet.last_action == [3, 0, 1, -1]  # veh0001's newest task; veh0009 has had none
    assert [r.backlog_cycles for r in state.rsus] == loads
    assert [r.rate_hz for r in state.rsus] == rates and state.rsus[2].nominal_rate_hz == sc.servers[2].rate_hz
    assert [(r.index, r.x, r.y) for r in state.rsus] == [(j, s.x, s.y) for j, s in enumerate(sc.servers)]
    assert [r.up for r in state.rsus] == [None, None, None, False, True] + [None] * (sc.n_servers - 5)
    # the phase table: recorded and fed tasks alike (the warm-up's NaN latency counted apart)
    assert [(r.method, r.phase, r.n) for r in state.phase_rows] == [("manual", "warmup", 1),
        ("manual", "phase1", 3), ("manual", "phase2", 0), ("manual", "phase3", 0)]  # fmt: skip
    assert state.phase_rows[1].mean == pytest.approx((0.2 + 0.6 + 0.1) / 3) and state.phase_rows[1].p99 == 0.6
    (series,) = state.latency
    assert (series.method, series.label) == ("manual", "d3qn (manual)")
    assert sum(series.n) == 4 and series.start_s == sorted(series.start_s)  # every finite latency, in time
    assert state.twin.current == job and state.twin.progress_sim_s == 12.5 and state.twin.jobs == [other, job]
    idle = _state(monitor, [other, job], busy=None)
    assert idle.twin.current is None and idle.twin.progress_sim_s is None


# ---- a finished run -----------------------------------------------------------------------------
def _experiment_outputs(sc: Scenario, out: Path) -> dict:
    methods = {"online": "Online", "dt-k1": "DT k=1"}
    runs: list[RunRecords] = []
    for m, offset in (("online", 0.5), ("dt-k1", 0.0)):
        for seed in (0, 1):
            records = [_record(t, f"veh{i:04d}", i, i % 3, offset + 0.1 * i, sc.phase_index(t))
                       for i, t in enumerate([1.0, 5.0, 12.0, 25.0, 40.0, 60.0])]
            if m == "online" and seed == 1:
                records.append(_record(65.0, "veh0099", 99, 1, math.inf, 3))  # a task that never finished
            events = [{"kind": "trigger", "time_s": 12.0 + seed}, {"kind": "sync", "time_s": 20.0 + seed}]
            runs.append(RunRecords(m, seed, records, events if m == "dt-k1" else []))
    meta = {"scenario": "reference", "resolved_scenario": json.loads(sc.model_dump_json()),
            "methods": [{"name": m, "label": label} for m, label in methods.items()], "seeds": [0, 1],
            "runs": [{"method": r.method, "seed": r.seed, "events": r.events} for r in runs]}
    report.write_run_outputs(out, [p.name for p in sc.phases], [p.start_s for p in sc.phases[1:]],
                             sc.duration_s, runs, methods, meta)
    return meta


def test_an_experiments_outputs_give_each_methods_series_phase_rows_and_first_seeds_events(sc,
                                                                                          tmp_path) -> None:
    _experiment_outputs(sc, tmp_path)
    state = finished_state(tmp_path)
    assert (state.live, state.done, state.seed, state.scenario) == (False, True, None, sc.name)  # two seeds
    assert state.label == "Online, DT k=1" and state.t == 65.0 and state.duration_s == sc.duration_s
    assert [(s.method, s.label) for s in state.latency] == [("online", "Online"), ("dt-k1", "DT k=1")]
    assert [sum(s.n) for s in state.latency] == [12, 12]  # online's infinite latency is left out
    assert [(r.method, r.phase) for r in state.phase_rows] == [(m, p.name) for m in ("online", "dt-k1")
                                                              for p in sc.phases]
    assert [r.n for r in state.phase_rows] == [4, 4, 2, 2] * 2  # two seeds x (1, 5 | 12, 25 | 40 | 60)
    assert state.phase_rows[3].n_nonfinite == 1 and state.phase_rows[7].n_nonfinite == 0
    assert state.events == [EventMark(method="dt-k1", kind="trigger", time_s=12.0),
                            EventMark(method="dt-k1", kind="sync", time_s=20.0)]  # seed 0's only
    assert [(r.backlog_cycles, r.up) for r in state.rsus] == [(None, None)] * sc.n_servers
    assert state.fleet is None and state.twin.jobs == [] and state.counters.ledger is None


def test_a_services_runs_outputs_give_its_seed_events_jobs_counters_and_why_it_ended(sc, tmp_path) -> None:
    events = [{"kind": "trigger", "time_s": 12.0, "job": "scheduled-1", "agents": 7},
              {"kind": "sync", "time_s": 20.5, "job": "scheduled-1", "agents": 5}]
    run = RunRecords("dt-k1", SEED, [_record(t, "veh0001", i, 1, 0.5, sc.phase_index(t))
                                     for i, t in enumerate([2.0, 11.0, 31.0])], events)
    job = JobView(job_id="scheduled-1", source="scheduled", reason="", state="synced", trigger_t=12.0,
                  sync_t=20.5)
    ledger = LedgerView(run_id="run-1", generated=4, completed=3, failed=0, in_flight=0, unaccounted=1,
                        duplicates_refused=2)
    why = "the PT was lost after t = 31 s (tick 62): its liveliness token is gone"
    services = ServicesRecord(label="mine: DT k=1", jobs=[job.model_dump(mode="json")], detector=None,
                              rejected_payloads={"twinloop/unit/pt/fleet": 2}, ledger=ledger.model_dump(),
                              incomplete=why, replayed_ticks=0,
                              pt={"tick": 62, "t": 31.0, "late_decisions": 4, "lost_states": 1, "restored_states": 6})
    meta = one_run(sc, parse_method("dt-k1"), SEED, 1.0, 9.5, 3, run.events, [], services, report.OUTPUTS)
    report.write_run_outputs(tmp_path, [p.name for p in sc.phases], [p.start_s for p in sc.phases[1:]],
                             sc.duration_s, [run], {"dt-k1": "mine: DT k=1"}, meta.model_dump(mode="json"))
    state = finished_state(tmp_path)
    assert (state.live, state.seed, state.tick, state.t, state.incomplete) == (False, SEED, 62, 31.0, why)
    assert state.label == "mine: DT k=1"  # the run's own label, not its method's
    assert [(s.method, s.label, sum(s.n)) for s in state.latency] == [("dt-k1", state.label, 3)]
    assert [r.n for r in state.phase_rows] == [1, 1, 1, 0]
    assert state.events == [EventMark(method="dt-k1", kind="trigger", time_s=12.0, job="scheduled-1"),
                            EventMark(method="dt-k1", kind="sync", time_s=20.5, job="scheduled-1")]
    assert state.twin.jobs == [job] and state.twin.current is None
    c = state.counters
    assert (c.late_decisions, c.lost_states, c.restored_states) == (4, 1, 6)
    assert c.ledger == ledger and c.rejected_payloads == {"twinloop/unit/pt/fleet": 2}


def test_a_directory_that_is_not_a_finished_run_is_refused(sc, tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="run.json"):
        finished_state(tmp_path)
    (tmp_path / "run.json").write_text(json.dumps({"scenario": "reference"}))  # no tasks.csv beside it
    with pytest.raises(FileNotFoundError, match="tasks.csv"):
        finished_state(tmp_path)


# ---- the routes, through the orchestrator's app -------------------------------------------------
@pytest.fixture()
def api(sc) -> tuple[Orchestrator, _Link, TestClient]:
    orch, link = _orch(sc)
    return orch, link, TestClient(make_app(orch), base_url="http://127.0.0.1")


def test_the_page_and_every_asset_it_loads_are_served_by_the_orchestrator(api) -> None:
    _, _, client = api
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assets = [a for a in re.findall(r'(?:src|href)="([^"]+)"', r.text) if not a.startswith("data:")]
    assert set(assets) >= {"/dashboard/plotly.min.js", "/dashboard/static/dashboard.js",
                           "/dashboard/static/dashboard.css"}
    assert all(a.startswith("/") for a in assets), assets  # nothing from a CDN: the page works air-gapped
    for asset in assets:
        got = client.get(asset)
        assert got.status_code == 200 and got.content, asset
    js = client.get("/dashboard/plotly.min.js")
    assert "javascript" in js.headers["content-type"] and len(js.content) > 1_000_000
    assert js.content == PLOTLY_JS.read_bytes()  # the plotly package's own copy
    assert client.get("/dashboard/static/dashboard.js").content
    assert client.get("/dashboard/static/dashboard.css").content
    assert client.get("/dashboard/static/nope.js").status_code == 404


def test_the_state_route_reflects_the_metrics_and_rsu_tokens_the_orchestrator_received(api, sc) -> None:
    orch, link, client = api
    tasks = [_task(11.0, "veh0001", 0, 2, 0.25, 1), _task(11.0, "veh0002", 1, 0, 0.75, 1)]
    loads = [2e8] * sc.n_servers
    orch.on_metrics(encode(_metrics(22, tasks, loads, vehicles_per_host={"host0": 2}, late_decisions=3,
                                    lost_states=1, restored_states=2)))
    orch.on_rsu_alive(link.keys.alive("rsu", "3"), False)
    orch.on_rsu_alive(f"{link.keys.root}/alive/rsu/other", True)  # not an RSU index: ignored
    r = client.get("/api/v1/dashboard/state")
    assert r.status_code == 200
    state = DashboardState.model_validate(r.json())
    assert (state.live, state.seed, state.label, state.done) == (True, SEED, orch.label, False)
    assert (state.tick, state.t, state.phase, state.hosts) == (22, 11.0, "phase1", {"host0": 2})
    assert [rsu.backlog_cycles for rsu in state.rsus] == loads
    assert [rsu.up for rsu in state.rsus] == [None] * 3 + [False] + [None] * (sc.n_servers - 4)
    assert [row.n for row in state.phase_rows] == [0, 2, 0, 0] and state.phase_rows[1].mean == 0.5
    c = state.counters
    assert (c.late_decisions, c.lost_states, c.restored_states) == (3, 1, 2)
    assert c.ledger is not None and c.ledger.completed == 2 and c.rejected_payloads == {}
    net = RoadNetwork.model_validate(client.get("/api/v1/dashboard/network").json())
    assert net.rsus == [[s.x, s.y] for s in sc.servers]


def test_a_tick_with_a_wrong_number_of_server_loads_is_refused_and_the_state_still_answers(sc) -> None:
    orch, link = _orch(sc)
    client = TestClient(make_app(orch), base_url="http://127.0.0.1", raise_server_exceptions=False)
    orch.on_metrics(encode(_metrics(2, [_task(1.0, "veh0001", 0, 1, 0.5, 0)], [0.0, 1e8, 2e8])))
    assert link.rejects.counts == {link.keys.metrics_tasks: 1} and orch.monitor.tick is None
    assert orch.ledger.view().completed == 0  # refused before anything was recorded
    r = client.get("/api/v1/dashboard/state")
    assert r.status_code == 200 and DashboardState.model_validate(r.json()).tick == 0


def test_a_malformed_or_foreign_fleet_is_refused_counted_and_changes_nothing(api) -> None:
    orch, link, client = api
    good = FleetPositions(run_id="run-1", tick=4, t=2.0, vehicles=["veh0001", "veh0002"], x=[1.0, 2.0],
                          y=[3.0, 4.0])
    for bad in (FleetPositions.model_construct(**(good.model_dump() | {"x": [1.0]})),  # columns out of line
                FleetPositions.model_construct(**(good.model_dump() | {"y": [3.0, math.nan]})),
                good.model_copy(update={"run_id": "run-2"})):  # a restarted PT's: another run
        orch.on_fleet(encode(bad))
    orch.on_fleet(b"\x93garbage")
    assert link.rejects.counts == {link.keys.pt_fleet: 4} and orch.monitor.fleet is None
    orch.on_fleet(encode(good))
    state = DashboardState.model_validate(client.get("/api/v1/dashboard/state").json())
    assert state.fleet is not None and (state.fleet.vehicles, state.fleet.x) == (good.vehicles, good.x)
    assert state.fleet.last_action == [-1, -1] and state.counters.rejected_payloads == {link.keys.pt_fleet: 4}


def test_twin_progress_is_shown_for_its_job_and_a_malformed_one_is_counted(api) -> None:
    orch, link, _ = api
    orch.on_twin_progress(encode(TwinJob(job_id="rest-1", state="training", progress_sim_s=40.0)))
    orch.on_twin_progress(encode(TwinJob(job_id="rest-1", state="training", progress_sim_s=80.0)))
    bad = TwinJob.model_construct(job_id="rest-1", state="exploded", progress_sim_s=99.0)  # no such state
    orch.on_twin_progress(encode(bad))
    assert orch.monitor.twin_progress == {"rest-1": 80.0}
    assert link.rejects.counts == {link.keys.twin_progress: 1}


# ---- the stream, on its own ---------------------------------------------------------------------
def _events(text: str) -> list[dict[str, str]]:
    """Server-sent events as {field: value}, one per blank-line-separated block."""
    return [dict(line.split(": ", 1) for line in block.splitlines() if ": " in line)
            for block in text.split("\n\n") if block.strip()]


def _stream(sc: Scenario, live: bool, settings: DashboardSettings) -> tuple[list[dict[str, str]], float]:
    monitor, ticks = LiveMonitor(sc, []), iter(range(1, 1000))

    def state() -> DashboardState:  # a newer tick each time: every event carries a fresh state
        monitor.observe_tick(_metrics(next(ticks), [], []))
        return _state(monitor)

    app = FastAPI()
    dashboard.mount(app, sc, state, live=lambda: live, settings=settings)
    started = time.monotonic()
    with TestClient(app).stream("GET", "/api/v1/dashboard/stream") as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        text = "".join(r.iter_text())
    return _events(text), time.monotonic() - started


def test_the_stream_sends_fresh_states_a_few_times_a_second_and_ends_by_itself(sc) -> None:
    settings = DashboardSettings(stream_period_s=0.05, stream_max_s=1.0)  # 20 periods: 3 arrive on a loaded machine too
    events, took = _stream(sc, True, settings)
    assert took < 5.0  # bounded: the browser reconnects, the server holds no stream for ever
    assert len(events) >= 3, events
    assert all(e["retry"] == str(settings.retry_ms) for e in events)
    states = [DashboardState.model_validate_json(e["data"]) for e in events]
    ticks = [s.tick for s in states]
    assert ticks == sorted(set(ticks)) and all(s.live for s in states)


def test_a_finished_runs_stream_sends_its_state_at_the_slower_period(sc) -> None:
    settings = DashboardSettings(stream_period_s=0.01, finished_period_s=0.5, stream_max_s=0.3)
    events, _ = _stream(sc, False, settings)
    assert len(events) == 1  # the next one would be due after the stream's end


# ---- the cache ----------------------------------------------------------------------------------
def test_the_cached_state_is_computed_once_per_max_age_however_many_calls() -> None:
    calls: list[float] = []

    def compute():
        calls.append(time.monotonic())
        return len(calls)  # stands for a state: which computation it came from

    cached = CachedState(compute, max_age_s=0.2)
    assert [cached() for _ in range(20)] == [1] * 20 and len(calls) == 1
    time.sleep(0.25)
    assert cached() == 2 and cached() == 2 and len(calls) == 2


# ---- twinloop view ------------------------------------------------------------------------------
def test_view_of_a_directory_that_is_not_a_run_is_an_input_error_and_starts_no_server(tmp_path, monkeypatch,
                                                                                      capsys) -> None:
    served: list[object] = []
    monkeypatch.setattr(dashboard.uvicorn, "run", lambda app, **kw: served.append(app))
    assert cli.main(["view", str(tmp_path)]) == 2
    assert served == [] and "view:" in capsys.readouterr().err


def test_view_serves_a_finished_runs_state_on_the_given_port(sc, tmp_path, monkeypatch) -> None:
    _experiment_outputs(sc, tmp_path)
    served: list[tuple[FastAPI, dict]] = []
    monkeypatch.setattr(dashboard.uvicorn, "run", lambda app, **kw: served.append((app, kw)))
    assert cli.main(["view", str(tmp_path), "--port", "8123"]) == 0
    ((app, kw),) = served
    assert (kw["host"], kw["port"]) == ("127.0.0.1", 8123)
    client = TestClient(app)
    state = DashboardState.model_validate(client.get("/api/v1/dashboard/state").json())
    assert not state.live and [s.method for s in state.latency] == ["online", "dt-k1"]
    assert client.get("/").status_code == 200


def test_a_synced_jobs_prediction_is_scored_once_its_window_has_passed() -> None:
    import numpy as np

    from proto.messages import Prediction

    twin = TwinJob(job_id="j1", state="synced", prediction=Prediction(window_s=10.0, tasks=5, mean=2.0, p90=3.0,
                                                                       p99=4.0))
    jobs = [JobView(job_id="j1", source="rest", reason="", state="synced", twin=twin),
            JobView(job_id="j2", source="rest", reason="", state="training")]
    events = [EventMark(method="dt-k1", kind="sync", time_s=5.0, job="j1")]
    sim_time, latency = np.array([4.0, 5.0, 9.5, 14.5, 15.0]), np.array([9.0, 1.0, 3.0, float("nan"), 9.0])
    assert realised_means(jobs, events, sim_time, latency, t=14.0) == {}  # the window [5, 15) has not passed
    assert realised_means(jobs, events, sim_time, latency, t=15.0) == {"j1": 2.0}  # its finite tasks only
