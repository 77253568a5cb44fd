"""src/twinloop/schedule.py: the one twin schedule (triggers, skip-while-busy, sync times, seeds, content)."""

from __future__ import annotations

from helpers import grid_scenario

from twinloop.scenario import load_scenario, with_overrides
from twinloop.schedule import TwinSchedule, twin_seed


def test_triggers_come_due_once_at_the_scenarios_times() -> None:
    sc = grid_scenario()
    s = TwinSchedule(sc, 1, k=2)
    times = sc.trigger_times(2)
    assert s.pending_triggers == times and len(times) >= 2
    assert s.triggers_due(times[0] - 1.0) == []
    assert s.triggers_due(times[0]) == [times[0]]
    assert s.triggers_due(times[0]) == []
    assert TwinSchedule(sc, 1).pending_triggers == []  # no k: manual triggers only
    given = TwinSchedule(sc, 1, at=[30.0, 10.0])  # times of its own (dt-oracle's), due as the scenario's are
    assert given.pending_triggers == [10.0, 30.0] and given.triggers_due(10.0) == [10.0]


def test_a_trigger_while_busy_is_skipped_and_the_sync_frees_the_twin() -> None:
    sc = grid_scenario()
    s = TwinSchedule(sc, 1)
    plan = s.plan(t_dt_s=100.0)
    job = s.begin("a", 50.0, plan)
    assert job is not None and job.index == 0 and job.seed == twin_seed(1, 0)
    assert job.sync_t == 50.0 + 100.0 / sc.twin.speedup
    assert s.begin("b", 51.0, plan) is None  # skipped
    assert s.sync_due(job.sync_t - 0.1) is None and s.sync_due(job.sync_t) is job
    s.end("a")
    assert s.begin("c", 60.0, plan).index == 1  # skipped triggers do not count


def test_multi_scenario_jobs_take_longer_and_t_dt_defaults_to_the_scenarios() -> None:
    sc = grid_scenario()
    s = TwinSchedule(sc, 1)
    multi = s.plan(multi=True)
    assert multi.t_dt_s == sc.twin.t_dt_s
    assert s.sync_delay(multi) == len(sc.twin.multi_scenarios) * sc.twin.t_dt_s / sc.twin.speedup


def test_twin_seeds_differ_per_trigger_and_run() -> None:
    assert len({twin_seed(1, 0), twin_seed(1, 1), twin_seed(2, 0)}) == 3
    assert twin_seed(1, 0) == twin_seed(1, 0)


def test_a_paused_physical_side_syncs_at_the_triggers_own_time() -> None:
    sc = with_overrides(load_scenario("reference"), {"twin.physical_while_training": "paused"})
    schedule = TwinSchedule(sc, 1, k=1)
    job = schedule.begin("j", 525.5, schedule.plan(multi=True))
    assert schedule.sync_delay(job.plan) == 0.0 and job.sync_t == 525.5 and schedule.sync_due(525.5) is job


def test_a_rewind_undoes_the_triggers_after_its_time_and_their_seeds() -> None:
    """The physical side went back to t (a PT resumed from its checkpoint): triggers after t are due again, and
    the job triggered again gets the seed the undone one had; a job triggered before t stays busy."""
    sc = grid_scenario()
    s = TwinSchedule(sc, 1, k=2)
    times = sc.trigger_times(2)
    plan = s.plan(t_dt_s=1.0)
    assert s.triggers_due(times[0]) and s.begin("a", times[0], plan).index == 0
    s.end("a")
    assert s.triggers_due(times[1]) and s.begin("b", times[1], plan).index == 1
    assert s.rewind(times[1] + 1.0) == [] and s.busy.job_id == "b"  # b's trigger is before: its sync is ahead
    assert s.rewind(times[1] - 1.0) == ["b"] and s.busy is None
    assert s.pending_triggers == times[1:]
    assert s.triggers_due(times[1]) == [times[1]]
    again = s.begin("b2", times[1], plan)
    assert again.index == 1 and again.seed == twin_seed(1, 1)
