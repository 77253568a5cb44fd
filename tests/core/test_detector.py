"""twinloop.detector: the ChangeDetector on synthetic per-tick task streams, and how its detections are judged
against what really changed."""

from __future__ import annotations

import numpy as np
import pytest

from twinloop.detector import (
    FEATURES,
    Change,
    ChangeDetector,
    judge_detections,
    oracle_trigger_times,
    random_detection_chances,
    true_changes,
)
from twinloop.scenario import DetectorConfig, load_scenario, with_overrides
from twinloop.world import draw_outages

STEP = 0.5


def _feed(det: ChangeDetector, rng: np.random.Generator, t0: float, t1: float, demand=1.0e9, vehicles=40,
          arrival_mean=1.0, capacity=4.4e10, fixed_tasks: int | None = None) -> list:
    """Ticks in (t0, t1] (t0 itself too when t0 == 0); per vehicle Poisson arrivals; returns detections."""
    out = []
    k0 = 0 if t0 == 0 else round(t0 / STEP) + 1
    for k in range(k0, round(t1 / STEP) + 1):
        t = k * STEP
        n = fixed_tasks if fixed_tasks is not None else int(rng.poisson(vehicles * STEP / arrival_mean))
        d = demand(t) if callable(demand) else demand
        demands = np.maximum(1e8, rng.normal(d, 0.3 * d, n))
        datas = np.maximum(1e3, rng.normal(5e6, 1.5e6, n))
        latency = rng.exponential(0.4, n)
        v = vehicles(t) if callable(vehicles) else vehicles
        got = det.observe(t, demands, datas, latency, capacity, v)
        if got is not None:
            out.append(got)
    return out


def test_detector_stationary_input_never_fires() -> None:
    for seed in range(3):
        det = ChangeDetector()
        assert _feed(det, np.random.default_rng(seed), 0.0, 1000.0) == []
        assert det.reference is not None and det.detections == []


def test_detector_demand_step_fires_within_two_windows() -> None:
    det = ChangeDetector()
    change = 500.0
    rng = np.random.default_rng(7)
    assert _feed(det, rng, 0.0, change) == []
    got = _feed(det, rng, change, 1000.0, demand=1.3e9)
    assert len(got) == 1
    assert got[0].feature == "demand"
    assert change < got[0].t <= change + 2 * det.config.window_s
    assert got[0].change == pytest.approx(0.3, abs=0.05)
    assert det.reference["demand"] == pytest.approx(1.3e9, rel=0.05)  # the new regime is the reference


def test_detector_vehicle_count_change_fires() -> None:
    det = ChangeDetector()
    rng = np.random.default_rng(8)
    assert _feed(det, rng, 0.0, 400.0) == []
    got = _feed(det, rng, 400.0, 700.0, vehicles=52)  # +30 % vehicles, same per-vehicle arrival rate
    assert len(got) == 1 and got[0].feature == "vehicles"
    assert 400.0 < got[0].t <= 400.0 + 2 * det.config.window_s


def test_detector_cooldown_suppresses_a_second_detection() -> None:
    def run(cooldown_s: float) -> list:
        det = ChangeDetector(DetectorConfig(cooldown_s=cooldown_s))
        rng = np.random.default_rng(9)
        # demand +30 % after t = 500, +30 % again right after the first detection (t = 550)
        return _feed(det, rng, 0.0, 800.0, demand=lambda t: 1e9 if t <= 500 else (1.3e9 if t <= 550 else 1.69e9))

    with_cooldown = [d.t for d in run(100.0)]
    without = [d.t for d in run(0.0)]
    assert without[:2] == [550.0, 600.0]  # without a cooldown the second shift fires at the next window
    assert with_cooldown[0] == 550.0
    assert 600.0 not in with_cooldown  # suppressed: only 50 s after the first detection
    assert all(t - 550.0 >= 100.0 for t in with_cooldown[1:])


def test_detector_needs_min_tasks_per_window() -> None:
    det = ChangeDetector()
    # one task every 4th tick = 25 tasks per 50 s window (< min_tasks = 40), with wild swings of every
    # feature from window to window: no window is ever summarised, so nothing can fire
    for k in range(2001):
        t = k * STEP
        mult = 3.0 if int(t // 50) % 2 else 0.3
        n = 1 if k % 4 == 0 else 0
        got = det.observe(t, [1e9 * mult] * n, [5e6 * mult] * n, [0.4 * mult] * n, 4.4e10 * mult, int(40 * mult))
        assert got is None
    assert det.reference is None and det.last_window is None and det.detections == []
    # the same swings with enough tasks do fire
    det = ChangeDetector()
    fired = [det.observe(k * STEP, [1e9 * (3.0 if int(k * STEP // 50) % 2 else 0.3)] * 2, [5e6] * 2, [0.4] * 2,
                         4.4e10, 40) for k in range(401)]
    assert any(f is not None for f in fired)


def test_true_changes_are_the_phase_starts_and_each_outages_start_and_end() -> None:
    sc = load_scenario("outages")
    changes = true_changes(sc, seed=3)
    outages = draw_outages(sc, 3)
    assert [c.t for c in changes] == sorted(c.t for c in changes)
    assert [(c.kind, c.t) for c in changes if c.kind == "phase change"] == [("phase change", 500.0)]
    assert sorted(c.t for c in changes if c.kind == "outage start") == [o.start_s for o in outages]
    assert sorted(c.t for c in changes if c.kind == "outage end") == sorted(o.end_s for o in outages)
    assert {c.features for c in changes if c.kind != "phase change"} == {frozenset({"capacity"})}
    assert len(outages) == 4 and true_changes(sc, seed=4) != changes  # drawn per seed
    assert oracle_trigger_times(sc, 3) == [c.t for c in changes if c.kind != "outage end"]
    assert [c.kind for c in true_changes(load_scenario("reference"), seed=3)] == ["phase change"] * 3


def test_a_phase_change_moves_the_features_its_definition_changes() -> None:
    """The reference: phase 1 keeps the servers' rates, phases 2 and 3 change them (and every other feature);
    latency is never one (it is what every change, and learning, moves)."""
    sc = load_scenario("reference")
    assert [c.features for c in true_changes(sc, seed=1)] == [
        frozenset({"vehicles", "arrival_rate", "demand", "data"}), *[frozenset(FEATURES) - {"latency"}] * 2]
    same = with_overrides(sc, {"phases.1.vehicles": 45, "phases.1.arrival_mean_s": 10.0,
                               "phases.1.weights": [4, 4, 4, 4, 14, 16]})  # warm-up's mix, twice the weights
    assert true_changes(same, seed=1)[0].features == frozenset()


def test_a_detection_explains_the_latest_change_within_the_horizon_once() -> None:
    a, b, c = Change("phase change", 500.0), Change("outage start", 900.0), Change("outage end", 1200.0)
    judged = judge_detections([a, b, c], [(t, "demand") for t in [560.0, 610.0, 1000.0, 1400.0, 1349.0]],
                              horizon_s=150.0)
    assert judged.delays == {a: 60.0, b: 100.0, c: 149.0}
    assert judged.false_alarms == [610.0, 1400.0]  # a second detection of a; nothing within 150 s before 1400
    missed = judge_detections([a, b], [], horizon_s=150.0)
    assert missed.delays == {a: None, b: None} and missed.false_alarms == []


def test_feature_matched_credit_takes_only_a_feature_the_change_moves() -> None:
    """An arrival-rate alarm after an outage starts explains nothing; a capacity one does, even after a later
    phase change that keeps the capacity; latency explains nothing."""
    outage = Change("outage start", 900.0, frozenset({"capacity"}))
    phase = Change("phase change", 950.0, frozenset({"vehicles", "arrival_rate"}))
    detections = [(920.0, "arrival_rate"), (960.0, "capacity"), (970.0, "latency"), (990.0, "vehicles")]
    loose = judge_detections([outage, phase], detections, horizon_s=150.0)
    assert loose.delays == {outage: 20.0, phase: 10.0} and loose.false_alarms == [970.0, 990.0]
    matched = judge_detections([outage, phase], detections, horizon_s=150.0, match_features=True)
    assert matched.delays == {outage: 60.0, phase: 40.0} and matched.false_alarms == [920.0, 970.0]


def test_a_random_detectors_chance_is_its_alarms_odds_of_landing_in_each_credit_span() -> None:
    a = Change("phase change", 100.0, frozenset({"vehicles"}))
    b = Change("outage start", 200.0, frozenset({"capacity"}))
    c = Change("outage end", 950.0, frozenset({"capacity"}))
    changes, duration, horizon = [a, b, c], 1000.0, 150.0
    # any feature: a until b (100 s), b its 150 s, c until the run's end (50 s)
    loose = random_detection_chances(changes, ["vehicles", "capacity"], duration, horizon)
    assert loose == pytest.approx({a: 1 - 0.9**2, b: 1 - 0.85**2, c: 1 - 0.95**2})
    # feature matched: a vehicles alarm may credit a alone (b does not take it: 150 s), a capacity alarm b or c
    matched = random_detection_chances(changes, ["vehicles", "capacity"], duration, horizon, match_features=True)
    assert matched == pytest.approx({a: 0.15, b: 0.15, c: 0.05})
    assert random_detection_chances(changes, [], duration, horizon) == {a: 0.0, b: 0.0, c: 0.0}


def test_the_random_detectors_chance_matches_a_seeded_simulation_of_it() -> None:
    """The exact chances against alarms actually drawn (seed 2024) and judged by judge_detections."""
    changes = [Change("phase change", 500.0, frozenset({"vehicles", "demand"})),
               Change("outage start", 560.0, frozenset({"capacity"})),
               Change("outage end", 860.0, frozenset({"capacity"})), Change("phase change", 900.0, frozenset({"demand"}))]
    features, duration, horizon, trials = ["capacity", "demand", "vehicles", "capacity", "latency"], 1500.0, 150.0, 4000
    rng = np.random.default_rng(2024)
    for match in (False, True):
        exact = random_detection_chances(changes, features, duration, horizon, match)
        found = dict.fromkeys(changes, 0)
        for _ in range(trials):
            judged = judge_detections(changes, list(zip(rng.uniform(0, duration, len(features)), features,
                                                        strict=True)), horizon, match)
            for change, delay in judged.delays.items():
                found[change] += delay is not None
        assert {c: n / trials for c, n in found.items()} == pytest.approx(exact, abs=0.025)
