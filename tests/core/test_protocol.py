"""twinloop.protocol: the twin's decisions at tick boundaries against a recording port (both engines drive it)."""

from __future__ import annotations

import pytest

from twinloop.methods import parse_method
from twinloop.protocol import MAX_REQUESTS, TwinEvent, TwinProtocol
from twinloop.scenario import Scenario, load_scenario, parse_scenario, with_overrides
from twinloop.schedule import TwinJobSlot
from twinloop.world import draw_outages

SEED = 3


class RecordingPort:
    """Every call the protocol makes, in order; `failing` names the calls that raise."""

    def __init__(self, failing: tuple[str, ...] = ()) -> None:
        self.calls: list[tuple] = []
        self.events: list[TwinEvent] = []
        self.failing = failing
        self.jobs = 0

    def _call(self, *call) -> None:
        self.calls.append(call)
        if call[0] in self.failing:
            raise RuntimeError(f"{call[0]} failed")

    def new_job(self, source: str, reason: str) -> str:
        self.jobs += 1
        return f"{source}-{self.jobs}"

    def trigger(self, job: TwinJobSlot, reason: str) -> int:
        self._call("trigger", job.job_id, job.trigger_t)
        return 7

    def sync(self, job: TwinJobSlot) -> int:
        self._call("sync", job.job_id)
        return 5

    def exploit(self) -> None:
        self._call("exploit")

    def landed(self, t: float | None) -> float:
        return -1.0 if t is None else t

    def skipped(self, job_id: str, t: float) -> None:
        self._call("skipped", job_id, t)

    def failed(self, job_id: str, exc: Exception) -> None:
        self.calls.append(("failed", job_id, str(exc)))

    def event(self, event: TwinEvent) -> None:
        self.events.append(event)

    def kinds(self) -> list[tuple[str, float]]:
        return [(e.kind, e.time_s) for e in self.events]


@pytest.fixture(scope="module")
def sc() -> Scenario:
    return load_scenario("reference").scaled(0.02)  # T_DT 10 s: a sync 0.4 s after its trigger


def test_a_method_is_read_once_into_the_schedule_plan_and_detector(sc) -> None:
    k2 = TwinProtocol(sc, SEED, parse_method("dt-multi-k2-250"), time_scale=0.02)
    assert k2.schedule.pending_triggers == sc.trigger_times(2) and k2.detector is None and k2.uses_twin
    assert (k2.plan.t_dt_s, k2.plan.multi, k2.plan.exploit) == (5.0, True, False)
    exploit = TwinProtocol(sc, SEED, parse_method("exploit-250"), time_scale=0.02)
    assert exploit.plan.exploit and exploit.schedule.pending_triggers == sc.trigger_times(1)
    detect = TwinProtocol(sc, SEED, parse_method("dt-detect"))
    assert detect.schedule.pending_triggers == [] and detect.detector is not None and detect.uses_twin
    assert detect.plan.t_dt_s == sc.twin.t_dt_s  # the scenario's T_DT where the name gives none
    assert not TwinProtocol(sc, SEED, parse_method("online")).uses_twin


def test_the_oracle_triggers_at_the_first_boundary_at_or_after_each_true_change(sc) -> None:
    """dt-oracle: a scheduled trigger at each phase start after the warm-up and each outage's start (not its end),
    taken at the first tick boundary at or after it; one while the twin is busy is skipped as any other."""
    protocol = TwinProtocol(sc, SEED, parse_method("dt-oracle"), time_scale=0.02)
    assert protocol.schedule.pending_triggers == [p.start_s for p in sc.phases[1:]] and protocol.uses_twin
    assert protocol.detector is None and protocol.plan.t_dt_s == sc.twin.t_dt_s
    outages = load_scenario("outages")
    starts = [o.start_s for o in draw_outages(outages, SEED)]
    times = TwinProtocol(outages, SEED, parse_method("dt-oracle")).schedule.pending_triggers
    assert times == sorted([500.0, *starts]) and all(t % outages.step_s for t in starts)  # off the tick grid
    protocol, port = TwinProtocol(outages, SEED, parse_method("dt-oracle-2000")), RecordingPort()  # busy 80 s
    boundaries = [k * outages.step_s for k in range(int(outages.duration_s / outages.step_s) + 1)]
    for t in boundaries:
        protocol.at_boundary(t, port)
    taken = [min(b for b in boundaries if b >= x - 1e-9) for x in times]
    assert [t for kind, t in port.kinds() if kind in ("trigger", "skipped")] == taken
    assert [t for kind, t in port.kinds() if kind == "skipped"] == [taken[2]]  # 23 s after the outage before it


def test_a_due_sync_lands_before_a_trigger_at_the_same_boundary_and_a_busy_twin_skips(sc) -> None:
    first, second, third = sc.trigger_times(1)  # 10.51, 30.51, 50.51
    protocol, port = TwinProtocol(sc, SEED, parse_method("dt-k1-1000")), RecordingPort()  # a sync 40 s after
    protocol.at_boundary(first - sc.step_s, port)
    assert port.calls == []
    protocol.at_boundary(first, port)
    protocol.at_boundary(second, port)  # 40 s have not passed: the twin is busy
    assert port.kinds() == [("trigger", first), ("skipped", second)]
    assert port.calls[-1] == ("skipped", "scheduled-2", second)  # stamped with the boundary's time
    assert protocol.schedule.busy.sync_t == first + 40.0
    protocol.at_boundary(third, port)  # past the sync time: the sync lands first, then the trigger starts
    assert [c[0] for c in port.calls] == ["trigger", "skipped", "sync", "trigger"]
    assert port.kinds()[2:] == [("sync", third), ("trigger", third)]
    assert protocol.schedule.busy.job_id == "scheduled-3" and protocol.schedule.busy.index == 1  # skips spend none


def test_a_paused_physical_side_takes_the_sync_at_its_triggers_boundary_whatever_the_clock(sc) -> None:
    paused = with_overrides(sc, {"twin.physical_while_training": "paused"})
    for lands in (True, False):
        protocol, port = TwinProtocol(paused, SEED, parse_method("dt-k1"), lands_at_sync_time=lands), RecordingPort()
        first = paused.trigger_times(1)[0]
        protocol.at_boundary(first, port)
        assert port.kinds() == [("trigger", first), ("sync", first)] and protocol.schedule.busy is None


def test_realtime_lands_a_sync_when_trained_not_at_its_sync_time(sc) -> None:
    protocol, port = TwinProtocol(sc, SEED, parse_method("exploit-10"), lands_at_sync_time=False), RecordingPort()
    first = sc.trigger_times(1)[0]
    protocol.at_boundary(first, port)
    job = protocol.schedule.busy
    protocol.at_boundary(job.sync_t + 5.0, port)
    assert [c[0] for c in port.calls] == ["trigger"] and protocol.schedule.busy is job
    protocol.land(job, None, port)  # the engine saw it trained
    assert [c[0] for c in port.calls] == ["trigger", "sync", "exploit"]  # exploit after the agents are in
    assert port.kinds()[-1] == ("sync", -1.0) and protocol.schedule.busy is None


def test_a_detection_triggers_at_the_next_boundary_and_a_replayed_one_triggers_nothing(sc) -> None:
    data = sc.model_dump()
    data["detector"] = {"window_s": 1.0, "min_tasks": 1, "cooldown_s": 0.0, "thresholds": {"arrival_rate": 0.5}}
    detecting = parse_scenario(data)

    class Task:
        def __init__(self, demand: float) -> None:
            self.demand_cycles, self.data_bits, self.latency_s = demand, 1e6, 0.5

    for act in (True, False):
        protocol, port = TwinProtocol(detecting, SEED, parse_method("dt-detect-7")), RecordingPort()
        fired = [protocol.observe(k * 0.5, [Task(1e9 if k < 6 else 2e9)], [1e9] * 16, 1, port, act) for k in range(8)]
        assert [d.feature for d in fired if d is not None] == ["demand"]
        assert len(protocol.requests) == (1 if act else 0) and port.calls == []
        protocol.at_boundary(4.0, port)
        if act:
            assert [e.kind for e in port.events] == ["detected", "trigger"] and port.calls[0][1] == "detect-1"
            assert protocol.schedule.busy.plan.t_dt_s == 7.0
        else:
            assert port.events == [] and protocol.schedule.busy is None


def test_a_failed_trigger_or_sync_frees_the_twin_and_records_no_event(sc) -> None:
    first, second = sc.trigger_times(1)[:2]
    protocol, port = TwinProtocol(sc, SEED, parse_method("dt-k1")), RecordingPort(failing=("trigger",))
    protocol.at_boundary(first, port)
    assert port.calls[-1] == ("failed", "scheduled-1", "trigger failed") and protocol.schedule.busy is None
    assert port.events == []
    protocol, port = TwinProtocol(sc, SEED, parse_method("dt-k1")), RecordingPort(failing=("sync",))
    protocol.at_boundary(first, port)
    protocol.at_boundary(second, port)
    assert [c[0] for c in port.calls] == ["trigger", "sync", "failed", "trigger"]
    assert port.kinds() == [("trigger", first), ("trigger", second)]


def test_requests_are_bounded_and_taken_in_order_after_the_scheduled_ones(sc) -> None:
    protocol, port = TwinProtocol(sc, SEED, parse_method("dt-k1-2000")), RecordingPort()
    first = sc.trigger_times(1)[0]
    protocol.request("rest-a", protocol.plan, "rest", "a")
    protocol.request("rest-b", protocol.plan, "rest", "b")
    protocol.at_boundary(first, port)
    assert port.calls == [("trigger", "scheduled-1", first), ("skipped", "rest-a", first), ("skipped", "rest-b", first)]
    for i in range(MAX_REQUESTS):
        protocol.request(f"r{i}", protocol.plan, "rest", "flood")
    with pytest.raises(OverflowError, match="waiting for a tick boundary"):
        protocol.request("one-more", protocol.plan, "rest", "flood")
    assert len(protocol.requests) == MAX_REQUESTS
