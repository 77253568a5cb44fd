"""The deployment's Prometheus metrics, served by the orchestrator at /metrics.

What only the PT knows (the tick's legs, RSU backlogs, vehicles per host, late decisions) reaches the orchestrator
in every tick's `TickMetrics` over Zenoh and is re-exported here, so a deployment has one scrape target and no
extra port per process; the twin's job figures come with its jobs. Each orchestrator has its own registry.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
)
from prometheus_client.core import CounterMetricFamily
from prometheus_client.registry import Collector

from proto.messages import TickMetrics, TwinJob

disable_created_metrics()  # no `*_created` series: a scrape holds the families below and nothing else
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
LATENCY_BUCKETS_S = (0.25, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000)
LEG_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5)
JOB_BUCKETS_S = (0.1, 0.25, 0.5, 1, 2.5, 5, 10, 25, 50, 100, 250, 500, 1000)
BYTES_BUCKETS = tuple(10.0**k for k in range(5, 11))


class _Rejects(Collector):
    """Rejected payloads per key and reason, read from the service's counter at scrape time."""

    def __init__(self, counts: Callable[[], dict[tuple[str, str], int]]):
        self.counts = counts

    def collect(self) -> Iterable[CounterMetricFamily]:
        family = CounterMetricFamily("twinloop_rejected_payloads", "payloads refused, per key and reason",
                                     labels=["key", "reason"])
        for (key, reason), n in sorted(self.counts().items()):
            family.add_metric([key, reason], n)
        yield family


class MetricsExporter:
    def __init__(self, phase_names: list[str], rejects: Callable[[], dict[tuple[str, str], int]]):
        self.phase_names = phase_names
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.tasks = Counter("twinloop_tasks", "tasks completed, per phase and action (local or rsu<j>)",
                             ["phase", "action"], registry=r)
        self.latency = Histogram("twinloop_task_latency_seconds", "end-to-end task latency, per phase", ["phase"],
                                 buckets=LATENCY_BUCKETS_S, registry=r)
        self.decision_rtt = Histogram("twinloop_decision_rtt_seconds",
                                      "per tick with tasks: the hosts' decisions and the RSUs' offload replies",
                                      buckets=LEG_BUCKETS_S, registry=r)
        self.tick = Histogram("twinloop_tick_duration_seconds", "per tick with tasks: decide, offload and learn",
                              buckets=LEG_BUCKETS_S, registry=r)
        self.late = Gauge("twinloop_late_decisions", "decisions later than their tick (realtime), so far", registry=r)
        self.vehicles = Gauge("twinloop_vehicles", "vehicles per host", ["host"], registry=r)
        self.backlog = Gauge("twinloop_rsu_backlog_cycles", "each RSU's backlog after the last tick", ["rsu"],
                             registry=r)
        self.rate = Gauge("twinloop_rsu_rate_hz", "each RSU's service rate in the last tick", ["rsu"], registry=r)
        self.job = Histogram("twinloop_twin_job_seconds", "twin jobs' wall time, per part", ["part"],
                             buckets=JOB_BUCKETS_S, registry=r)
        self.job_bytes = Histogram("twinloop_twin_job_bytes", "agent states moved per twin job (snapshot, sync)",
                                   ["part"], buckets=BYTES_BUCKETS, registry=r)
        self.jobs = Counter("twinloop_twin_jobs", "twin jobs ended, per outcome", ["state"], registry=r)
        r.register(_Rejects(rejects))

    def observe_tick(self, m: TickMetrics) -> None:
        for task in m.tasks:
            phase = self.phase_names[task.phase]
            self.tasks.labels(phase, "local" if task.action == 0 else f"rsu{task.action - 1}").inc()
            self.latency.labels(phase).observe(task.latency_s)
        if m.decide_ms is not None and m.offload_ms is not None and m.outcome_ms is not None:
            self.decision_rtt.observe((m.decide_ms + m.offload_ms) / 1e3)
            self.tick.observe((m.decide_ms + m.offload_ms + m.outcome_ms) / 1e3)
        self.late.set(m.late_decisions)
        self.vehicles.clear()
        for host, n in m.vehicles_per_host.items():
            self.vehicles.labels(host).set(n)
        for j, load in enumerate(m.server_load_cycles):
            self.backlog.labels(str(j)).set(load)
        for j, rate in enumerate(m.server_rate_hz):
            self.rate.labels(str(j)).set(rate)

    def observe_job(self, state: str, twin: TwinJob | None) -> None:
        """A job that ended (synced or failed), with the twin's record of it if it got that far."""
        self.jobs.labels(state).inc()
        if twin is None:
            return
        for part, wall in (("snapshot", twin.snapshot_wall_s), ("train", twin.train_wall_s),
                           ("sync", twin.sync_wall_s)):
            if wall > 0:
                self.job.labels(part).observe(wall)
        for part, size in (("snapshot", twin.snapshot_bytes), ("sync", twin.sync_bytes)):
            if size > 0:
                self.job_bytes.labels(part).observe(size)

    def render(self) -> bytes:
        return generate_latest(self.registry)
