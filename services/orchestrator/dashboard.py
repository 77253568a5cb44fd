"""The operator's dashboard: one page (static/index.html, dashboard.js, dashboard.css, and plotly.min.js from the
plotly package: nothing from the internet) that the orchestrator serves at `/`, fed by one server-sent-event
stream of `DashboardState`, a few a second. `twinloop view DIR` serves the same page on a finished run's outputs
(tasks.csv and run.json alone).

`LiveMonitor` keeps what the page shows of a live run that the ledger and the jobs do not: the last tick's
servers and hosts, the fleet's positions (pt/fleet), each vehicle's last action, the twin's progress
(twin/progress), which RSUs are up (their liveliness tokens), and the run's latencies as columns, so that a
page costs no ledger query. The statistics are the report's (`twinloop.report.latency_bins`, `phase_table`).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import plotly
import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from proto.messages import FleetPositions, TickMetrics, TwinJob
from services.orchestrator.ledger import LedgerView
from services.orchestrator.views import JobView, PhaseRow
from twinloop import curves, report
from twinloop.errors import InputError
from twinloop.mobility import network_path
from twinloop.protocol import EventKind
from twinloop.records import TaskRecord
from twinloop.scenario import Scenario, load_scenario, parse_scenario

STATIC = Path(__file__).with_name("static")
PLOTLY_JS = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
LATENCY_BINS = 100  # bins of the latency-over-time chart across the run's duration


@dataclass(frozen=True)
class DashboardSettings:
    stream_period_s: float = 0.5  # a live page's update interval
    finished_period_s: float = 5.0  # a finished run's page: it only needs to know the server is still there
    stream_max_s: float = 600.0  # one stream ends after this; the browser's EventSource reconnects by itself
    retry_ms: int = 2000  # how soon a browser reconnects after the stream ends or the server goes


# ---- the page's data ----------------------------------------------------------------------------
class RoadNetwork(BaseModel):
    """The scenario's SUMO network, one polyline per edge (its middle lane), and the RSUs' positions."""

    edges: list[list[list[float]]] = Field(description="per edge, its middle lane's shape as [x, y] points (m)")
    bounds: list[float] = Field(description="xmin, ymin, xmax, ymax (m)")
    rsus: list[list[float]] = Field(description="per RSU, its [x, y] (m)")


class PhaseSpan(BaseModel):
    name: str
    start_s: float
    end_s: float


class LearningSeries(BaseModel):
    """One method's learning over time (its first seed's physical agents: twinloop.curves): per window of simulated
    time, its end, the agents' mean TD loss over the window's updates and their mean reward."""

    method: str
    label: str
    t_end: list[float]
    td_loss: list[float]
    reward: list[float | None]  # None: no outcome in that window


class LatencySeries(BaseModel):
    """One method's latency over time: per bin of simulated time with tasks, its start, count and statistics."""

    method: str
    label: str
    bin_s: float
    start_s: list[float]
    n: list[int]
    mean: list[float]
    p90: list[float]
    p99: list[float]


class EventMark(BaseModel):
    method: str
    kind: EventKind
    time_s: float
    job: str = ""


class FleetView(BaseModel):
    tick: int
    t: float
    vehicles: list[str]
    x: list[float]
    y: list[float]
    last_action: list[int] = Field(description="per vehicle, its last task's action: 0 local, j = RSU j-1; "
                                               "-1 before its first task")


class RsuView(BaseModel):
    index: int
    x: float
    y: float
    backlog_cycles: float | None = Field(description="after the last tick; null before the first")
    rate_hz: float
    nominal_rate_hz: float = Field(description="the scenario's rate; below it, the RSU is degraded")
    up: bool | None = Field(description="whether its process holds its liveliness token (null: not known)")


class CountersView(BaseModel):
    late_decisions: int = 0
    lost_states: int = 0
    restored_states: int = 0
    rejected_payloads: dict[str, int] = {}
    ledger: LedgerView | None = None


class TwinPanel(BaseModel):
    current: JobView | None = Field(description="the job the twin is busy with, if any")
    progress_sim_s: float | None = Field(description="simulated seconds the current job has trained")
    jobs: list[JobView]
    realised_mean_s: dict[str, float] = Field(
        default_factory=dict, description="job id -> the physical side's mean latency over the window its prediction "
        "covers (from its sync), once that window has passed: the prediction's score")


class DashboardState(BaseModel):
    live: bool = Field(description="false: a finished run's outputs")
    scenario: str
    seed: int | None
    label: str
    duration_s: float
    tick: int
    t: float
    phase: str | None
    done: bool
    incomplete: str | None
    phases: list[PhaseSpan]
    phase_rows: list[PhaseRow]
    latency: list[LatencySeries]
    learning: list[LearningSeries] = Field(default_factory=list, description="a finished run's training curves "
                                           "(curves.csv); a live one shows none yet (its hosts keep theirs)")
    events: list[EventMark]
    fleet: FleetView | None
    rsus: list[RsuView]
    hosts: dict[str, int] = Field(description="vehicles per host")
    counters: CountersView
    twin: TwinPanel


# ---- what both views compute the same way -------------------------------------------------------
def road_network(sc: Scenario) -> RoadNetwork:
    """The scenario's network (netgenerate's, cached) as the map draws it."""
    edges: list[list[list[float]]] = []
    for edge in ET.parse(network_path(sc.mobility.network)).getroot().iter("edge"):
        lanes = edge.findall("lane")
        if edge.get("function") == "internal" or not lanes:
            continue
        shape = lanes[len(lanes) // 2].get("shape", "")
        edges.append([[float(v) for v in point.split(",")[:2]] for point in shape.split()])
    points = np.array([p for e in edges for p in e] + [[s.x, s.y] for s in sc.servers])
    return RoadNetwork(edges=edges, bounds=[*points.min(axis=0).tolist(), *points.max(axis=0).tolist()],
                       rsus=[[s.x, s.y] for s in sc.servers])


def phase_spans(sc: Scenario) -> list[PhaseSpan]:
    return [PhaseSpan(name=p.name, start_s=p.start_s, end_s=p.end_s) for p in sc.phases]


def latency_series(method: str, label: str, sim_time: np.ndarray, latency: np.ndarray,
                   duration_s: float) -> LatencySeries:
    bin_s = max(duration_s / LATENCY_BINS, 0.5)
    b = report.latency_bins(sim_time, latency, bin_s)
    return LatencySeries(method=method, label=label, bin_s=bin_s, start_s=b["start_s"].tolist(), n=b["n"].tolist(),
                         mean=b["mean"].tolist(), p90=b["p90"].tolist(), p99=b["p99"].tolist())


def phase_rows(cols: dict[str, np.ndarray], methods: list[str], sc: Scenario) -> list[PhaseRow]:
    """The phase table (the report's), with a statistic of a phase without tasks as null."""
    rows = report.phase_table(cols, methods, [p.name for p in sc.phases])
    return [PhaseRow.model_validate({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                     for k, v in row.items()}) for row in rows]


# ---- a live run ---------------------------------------------------------------------------------
class LiveMonitor:
    """The live run's monitoring state, fed by the orchestrator's Zenoh callbacks (thread-safe)."""

    def __init__(self, sc: Scenario, recorded: list[TaskRecord]):
        self.sc = sc
        self._lock = threading.Lock()
        self._sim_time = [r.sim_time for r in recorded]
        self._latency = [r.latency_s for r in recorded]
        self._phase = [r.phase for r in recorded]
        self.last_action: dict[str, int] = {}
        for r in recorded:
            self.last_action[r.vehicle] = r.action
        self.tick: TickMetrics | None = None
        self.fleet: FleetPositions | None = None
        self.twin_progress: dict[str, float] = {}  # job id -> simulated seconds trained
        self.rsus_up: dict[int, bool] = {}
        self.curve = curves.LearningCurve()  # the physical agents' learning, every host's added up per tick

    def observe_tick(self, m: TickMetrics) -> None:
        with self._lock:
            if self.tick is None or m.tick >= self.tick.tick:
                self.tick = m
            self._learned(m)
            for task in m.tasks:
                self._sim_time.append(task.sim_time)
                self._latency.append(task.latency_s)
                self._phase.append(task.phase)
                self.last_action[task.vehicle] = task.action

    def observe_learning(self, m: TickMetrics) -> None:
        """Only the tick's learning step: a tick a predecessor recorded, replayed from the PT's history, so that a
        restarted orchestrator's curve still starts at the run's start."""
        with self._lock:
            self._learned(m)

    def _learned(self, m: TickMetrics) -> None:
        if m.learned is not None and (m.learned.updates or m.learned.outcomes):
            self.curve.add(m.t, curves.LearningStep(m.learned.updates, dict(m.learned.sums), m.learned.outcomes,
                                                    m.learned.reward_sum))

    def observe_fleet(self, fleet: FleetPositions) -> None:
        with self._lock:
            if self.fleet is None or fleet.tick >= self.fleet.tick:
                self.fleet = fleet

    def observe_twin(self, job: TwinJob) -> None:
        with self._lock:
            self.twin_progress[job.job_id] = job.progress_sim_s

    def observe_rsu(self, index: int, up: bool) -> None:
        if 0 <= index < self.sc.n_servers:
            with self._lock:
                self.rsus_up[index] = up

    def state(self, method: str, label: str, seed: int, jobs: list[JobView], busy_job: str | None,
              events: list[EventMark], counters: CountersView, done: bool, incomplete: str | None) -> DashboardState:
        """Everything the page shows, from this monitor and what the orchestrator passes in (`method`: the run's
        row, as in its tasks.csv)."""
        with self._lock:
            tick, fleet = self.tick, self.fleet
            sim_time, latency = np.array(self._sim_time, dtype=np.float64), np.array(self._latency, dtype=np.float64)
            phase = np.array(self._phase, dtype=np.int64)
            actions = [self.last_action.get(v, -1) for v in fleet.vehicles] if fleet is not None else []
            up, progress = dict(self.rsus_up), dict(self.twin_progress)
            learning = curve_series(method, label, self.curve)
        cols = {"method": np.full(len(phase), method), "seed": np.full(len(phase), seed), "phase": phase,
                "latency_s": latency}
        t = tick.t if tick is not None else 0.0
        rsus = [RsuView(index=j, x=s.x, y=s.y, nominal_rate_hz=s.rate_hz, up=up.get(j),
                        rate_hz=tick.server_rate_hz[j] if tick is not None else s.rate_hz,
                        backlog_cycles=tick.server_load_cycles[j] if tick is not None and tick.server_load_cycles
                        else None) for j, s in enumerate(self.sc.servers)]
        current = next((j for j in jobs if j.job_id == busy_job), None)
        return DashboardState(
            live=True, scenario=self.sc.name, seed=seed, label=label, duration_s=self.sc.duration_s,
            tick=tick.tick if tick is not None else 0, t=t, phase=self.sc.phases[self.sc.phase_index(t)].name,
            done=done, incomplete=incomplete, phases=phase_spans(self.sc),
            phase_rows=phase_rows(cols, [method], self.sc),
            latency=[latency_series(method, label, sim_time, latency, self.sc.duration_s)],
            learning=[learning] if learning is not None else [], events=events,
            fleet=None if fleet is None else FleetView(tick=fleet.tick, t=fleet.t, vehicles=fleet.vehicles, x=fleet.x,
                                                       y=fleet.y, last_action=actions),
            rsus=rsus, hosts=dict(tick.vehicles_per_host) if tick is not None else {}, counters=counters,
            twin=TwinPanel(current=current, progress_sim_s=progress.get(busy_job) if busy_job else None, jobs=jobs,
                           realised_mean_s=realised_means(jobs, events, sim_time, latency, t)),
        )  # fmt: skip


def realised_means(jobs: list[JobView], events: list[EventMark], sim_time: np.ndarray, latency: np.ndarray,
                   t: float) -> dict[str, float]:
    """Each synced job's prediction window [its sync, + window_s), once passed (t is the run's clock): the mean
    latency of the tasks the physical side completed in it."""
    landed = {e.job: e.time_s for e in events if e.kind == "sync"}
    out = {}
    for job in jobs:
        prediction = job.twin.prediction if job.twin is not None else None
        if prediction is None or job.job_id not in landed or t < landed[job.job_id] + prediction.window_s:
            continue
        start = landed[job.job_id]
        sel = (sim_time >= start) & (sim_time < start + prediction.window_s) & np.isfinite(latency)
        if sel.any():
            out[job.job_id] = float(latency[sel].mean())
    return out


# ---- a finished run -----------------------------------------------------------------------------
def finished_scenario(meta: dict) -> Scenario:
    """The run's scenario as it ran: the resolved one where run.json has it, else the named one."""
    if "resolved_scenario" in meta:
        return parse_scenario(meta["resolved_scenario"])
    return load_scenario(meta["scenario"])


def curve_series(method: str, label: str, curve: curves.LearningCurve) -> LearningSeries | None:
    """A live run's curve so far (its closed windows), as the page draws it; None before its first update."""
    points = [(p.t_end, p.means()) for p in curve.points if p.updates and "td_loss" in p.sums]
    if not points:
        return None
    return LearningSeries(method=method, label=label, t_end=[t for t, _ in points],
                          td_loss=[m["td_loss"] for _, m in points], reward=[m.get("reward") for _, m in points])


def learning_series(path: Path, methods: list[str], labels: dict[str, str], seed: int | None) -> list[LearningSeries]:
    """Each learning method's curve of its first seed's physical agents, from curves.csv (none without it)."""
    if not path.is_file() or seed is None:
        return []
    by_source = curves.read_csv(path)
    out = []
    for m in methods:
        series = by_source.get(f"{m}/seed{seed}/physical", {})
        if "td_loss" not in series:
            continue
        loss_t, loss = series["td_loss"]
        reward = dict(zip(*series.get("reward", ([], [])), strict=True))
        out.append(LearningSeries(method=m, label=labels.get(m, m), t_end=loss_t, td_loss=loss,
                                  reward=[reward.get(t) for t in loss_t]))
    return out


def finished_state(out_dir: Path) -> DashboardState:
    """The page's data from a run's outputs alone (tasks.csv, run.json): an experiment's grid (every method,
    pooled over its seeds) or one services run. Raises FileNotFoundError/ValueError on a directory that is not
    a finished run."""
    out_dir = Path(out_dir)
    for name in ("run.json", "tasks.csv"):
        if not (out_dir / name).is_file():
            raise FileNotFoundError(f"{out_dir}: no {name} (not a finished run's outputs)")
    meta = json.loads((out_dir / "run.json").read_text())
    sc = finished_scenario(meta)
    cols = report.read_tasks_csv(out_dir / "tasks.csv")
    methods = list(dict.fromkeys(cols["method"].tolist()))
    services = meta.get("services") or {}  # one services run: its own label, counters and jobs
    labels = {m["name"]: services.get("label", m["label"]) for m in meta.get("methods", [])}
    first: dict[str, list[dict]] = {}  # each method's events of its first seed, as the trajectory figure
    for run in meta.get("runs", []):
        first.setdefault(run["method"], run.get("events", []))
    marks = [EventMark(method=m, kind=e["kind"], time_s=e["time_s"], job=str(e.get("job", "")))
             for m, evs in first.items() for e in evs if e.get("kind") in ("trigger", "sync", "skipped")]
    pt = services.get("pt") or {}
    ledger = services.get("ledger")
    jobs = [JobView.model_validate(j) for j in services.get("jobs", [])]
    seeds = meta.get("seeds") or [None]
    return DashboardState(
        live=False, scenario=sc.name, seed=seeds[0] if len(seeds) == 1 else None,
        label=", ".join(labels.get(m, m) for m in methods), duration_s=sc.duration_s,
        tick=int(pt.get("tick", 0)), t=float(np.max(cols["sim_time"])) if len(cols["sim_time"]) else 0.0,
        phase=None, done=True, incomplete=services.get("incomplete"), phases=phase_spans(sc),
        phase_rows=phase_rows(cols, methods, sc),
        latency=[latency_series(m, labels.get(m, m), cols["sim_time"][cols["method"] == m],
                                cols["latency_s"][cols["method"] == m], sc.duration_s) for m in methods],
        learning=learning_series(out_dir / curves.CSV_FILE, methods, labels, seeds[0]),
        events=marks, fleet=None,
        rsus=[RsuView(index=j, x=s.x, y=s.y, backlog_cycles=None, rate_hz=s.rate_hz, nominal_rate_hz=s.rate_hz,
                      up=None) for j, s in enumerate(sc.servers)],
        hosts={},
        counters=CountersView(late_decisions=int(pt.get("late_decisions", 0)), lost_states=int(pt.get("lost_states", 0)),
                              restored_states=int(pt.get("restored_states", 0)),
                              rejected_payloads=services.get("rejected_payloads", {}),
                              ledger=LedgerView.model_validate(ledger) if ledger else None),
        twin=TwinPanel(current=None, progress_sim_s=None, jobs=jobs),
    )  # fmt: skip


# ---- the routes ---------------------------------------------------------------------------------
def mount(app: FastAPI, scenario: Scenario, state: Callable[[], DashboardState], live: Callable[[], bool],
          settings: DashboardSettings = DashboardSettings()) -> None:
    """The page at `/`, its assets, and its data: the road network once, then the state as a stream.
    `live()`: whether the state still changes (a finished run's page is sent its state every few seconds)."""
    network: list[RoadNetwork] = []  # built on the first request (netgenerate's network, cached on disk)
    app.mount("/dashboard/static", StaticFiles(directory=STATIC), name="dashboard-static")

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def dashboard_page() -> HTMLResponse:
        return HTMLResponse((STATIC / "index.html").read_text())

    @app.get("/dashboard/plotly.min.js", response_class=FileResponse, include_in_schema=False)
    def plotly_js() -> FileResponse:  # from the plotly package: the page works on an air-gapped site
        return FileResponse(PLOTLY_JS, media_type="text/javascript")

    @app.get("/api/v1/dashboard/network")
    def dashboard_network() -> RoadNetwork:
        """The scenario's road network and RSU positions, as the dashboard's map draws them."""
        if not network:
            network.append(road_network(scenario))
        return network[0]

    @app.get("/api/v1/dashboard/state")
    def dashboard_state() -> DashboardState:
        """What the dashboard shows, once."""
        return state()

    @app.get("/api/v1/dashboard/stream", response_class=EventSourceResponse)
    async def dashboard_stream(request: Request) -> AsyncIterator[ServerSentEvent]:
        """The dashboard's state as server-sent events (JSON `DashboardState`), a few a second while the run
        is live; each stream ends after a while and the browser reconnects by itself."""
        ends = time.monotonic() + settings.stream_max_s
        while time.monotonic() < ends and not await request.is_disconnected():
            now = await asyncio.to_thread(state)
            yield ServerSentEvent(data=now.model_dump(mode="json"), retry=settings.retry_ms)
            await asyncio.sleep(settings.stream_period_s if live() else settings.finished_period_s)


class CachedState:
    """The state computed at most once per `max_age_s`, however many pages are open."""

    def __init__(self, compute: Callable[[], DashboardState], max_age_s: float):
        self.compute, self.max_age_s = compute, max_age_s
        self._lock = threading.Lock()
        self._at, self._state = -math.inf, None

    def __call__(self) -> DashboardState:
        with self._lock:
            if self._state is None or time.monotonic() - self._at >= self.max_age_s:
                self._state, self._at = self.compute(), time.monotonic()
            return self._state


# ---- twinloop view ------------------------------------------------------------------------------
def view_app(out_dir: Path) -> FastAPI:
    """The dashboard of a finished run (its outputs read once)."""
    from fastapi_offline import FastAPIOffline

    state = finished_state(out_dir)
    app = FastAPIOffline(title="TwinLoop run view", version="1", description=f"The finished run in {out_dir}.")
    mount(app, finished_scenario(json.loads((Path(out_dir) / "run.json").read_text())), lambda: state,
          live=lambda: False)
    return app


def add_view_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="the dashboard of a finished run's outputs (tasks.csv, run.json) in a browser")
    p.add_argument("out_dir", type=Path, help="a run's output directory (twinloop experiment --out, or the "
                                              "orchestrator's --out)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8090)
    p.set_defaults(fn=_view)


def _view(args: argparse.Namespace) -> int:
    try:
        app = view_app(args.out_dir)
    except (OSError, ValueError, KeyError) as exc:  # not a run's outputs, or not one this version can read
        raise InputError(f"view: {exc}") from None
    print(f"the run in {args.out_dir}: http://{args.host}:{args.port}/", flush=True)
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning")
    return 0
