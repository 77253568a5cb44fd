"""services/orchestrator/metrics.py: every family the deployment exports, parsed with prometheus_client's own
parser, fed from TickMetrics and twin jobs as the orchestrator feeds it (the route: test_service.py)."""

from __future__ import annotations

from helpers import METRIC_FAMILIES
from prometheus_client.parser import text_string_to_metric_families

from proto import RejectCounter
from proto.messages import TaskMetric, TickMetrics, TwinJob
from services.orchestrator.metrics import MetricsExporter


def _task(task_id: int, action: int, latency: float, phase: int) -> TaskMetric:
    return TaskMetric(sim_time=1.0, vehicle="veh0001", task_id=task_id, template=0, demand_cycles=1e9,
                      data_bits=1e6, action=action, latency_s=latency, phase=phase)


def _samples(exporter: MetricsExporter) -> dict[str, dict[tuple, float]]:
    out: dict[str, dict[tuple, float]] = {}
    for family in text_string_to_metric_families(exporter.render().decode()):
        for s in family.samples:
            out.setdefault(s.name, {})[tuple(sorted(s.labels.items()))] = s.value
    return out


def test_every_family_is_exported_from_ticks_jobs_and_rejects() -> None:
    rejects = RejectCounter("unit")
    exporter = MetricsExporter(["warmup", "phase1"], rejects.reasons)
    exporter.observe_tick(TickMetrics(
        run_id="r", tick=3, t=1.5, generated_total=3, server_rate_hz=[2e9, 1e9], vehicles=2,
        tasks=[_task(0, 0, 0.4, 0), _task(1, 2, 3.0, 1), _task(2, 2, 30.0, 1)],
        server_load_cycles=[5e8, 0.0], vehicles_per_host={"host0": 2}, late_decisions=4,
        decide_ms=3.0, offload_ms=2.0, outcome_ms=15.0))  # fmt: skip
    exporter.observe_job("synced", TwinJob(job_id="j", state="synced", snapshot_wall_s=0.8, train_wall_s=12.0,
                                           sync_wall_s=0.6, snapshot_bytes=119_000_000, sync_bytes=118_000_000))
    exporter.observe_job("failed", None)
    rejects.reject("twinloop/d/metrics/tasks", "TickMetrics: 3 server rates, expected 16")
    rejects.reject("twinloop/d/metrics/tasks", "TickMetrics: 5 server rates, expected 16")
    families = {f.name for f in text_string_to_metric_families(exporter.render().decode())}
    assert families == METRIC_FAMILIES
    s = _samples(exporter)
    assert s["twinloop_tasks_total"] == {(("action", "local"), ("phase", "warmup")): 1.0,
                                         (("action", "rsu1"), ("phase", "phase1")): 2.0}
    assert s["twinloop_task_latency_seconds_count"][(("phase", "phase1"),)] == 2.0
    assert s["twinloop_task_latency_seconds_sum"][(("phase", "phase1"),)] == 33.0
    assert s["twinloop_task_latency_seconds_bucket"][(("le", "5.0"), ("phase", "phase1"))] == 1.0
    assert s["twinloop_decision_rtt_seconds_sum"][()] == 0.005 and s["twinloop_tick_duration_seconds_sum"][()] == 0.02
    assert s["twinloop_late_decisions"][()] == 4.0 and s["twinloop_vehicles"] == {(("host", "host0"),): 2.0}
    assert s["twinloop_rsu_backlog_cycles"][(("rsu", "0"),)] == 5e8 and s["twinloop_rsu_rate_hz"][(("rsu", "1"),)] == 1e9
    assert s["twinloop_twin_job_seconds_sum"][(("part", "train"),)] == 12.0
    assert s["twinloop_twin_job_bytes_sum"][(("part", "sync"),)] == 118_000_000
    assert s["twinloop_twin_jobs_total"] == {(("state", "synced"),): 1.0, (("state", "failed"),): 1.0}
    assert s["twinloop_rejected_payloads_total"] == {
        (("key", "twinloop/d/metrics/tasks"), ("reason", "TickMetrics")): 2.0}


def test_a_host_that_left_is_not_exported_any_more() -> None:
    exporter = MetricsExporter(["warmup"], lambda: {})
    for hosts in ({"host0": 3, "host1": 2}, {"host0": 5}):
        exporter.observe_tick(TickMetrics(run_id="r", tick=1, t=0.5, tasks=[], generated_total=0,
                                          server_rate_hz=[1e9], vehicles=5, vehicles_per_host=hosts))
    assert _samples(exporter)["twinloop_vehicles"] == {(("host", "host0"),): 5.0}
