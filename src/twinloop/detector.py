"""A change detector on the streams the orchestrator (and an in-process `dt-detect` run) observes, never on the
scenario's phase announcements.

Every `window_s` simulated seconds it summarises the window: mean task demand and data size, arrival
rate per vehicle, total RSU capacity, vehicle count, mean latency. Once a reference window is set (the
first full window, and after every detection), a later window fires when any feature moved by more than
its relative threshold. A cooldown keeps one shift from firing twice. The numbers are the scenario's
`detector` section (`twinloop.scenario.DetectorConfig`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from twinloop.scenario import DetectorConfig, DetectorThresholds, Phase, Scenario
from twinloop.world import draw_outages

FEATURES = tuple(DetectorThresholds.model_fields)


@dataclass
class Detection:
    t: float
    feature: str
    change: float  # relative change of the feature that fired (largest)
    window: dict[str, float]
    reference: dict[str, float]


@dataclass
class ChangeDetector:
    config: DetectorConfig = field(default_factory=DetectorConfig)
    reference: dict[str, float] | None = None
    detections: list[Detection] = field(default_factory=list)
    _start: float | None = None
    _demand: list[float] = field(default_factory=list)
    _data: list[float] = field(default_factory=list)
    _latency: list[float] = field(default_factory=list)
    _capacity: list[float] = field(default_factory=list)
    _vehicles: list[float] = field(default_factory=list)
    _last_fire: float = -1e18
    last_window: dict[str, float] | None = None

    def observe(self, t: float, demands, datas, latencies, capacity_hz: float, vehicles: int) -> Detection | None:
        """Feed one tick's observations; returns a Detection when this tick closes a window that fired."""
        if self._start is None:
            self._start = t
        self._demand += list(demands)
        self._data += list(datas)
        self._latency += list(latencies)
        self._capacity.append(capacity_hz)
        self._vehicles.append(vehicles)
        if t - self._start < self.config.window_s:
            return None
        window = self._summarise(t - self._start)
        self._start, self._demand, self._data, self._latency, self._capacity, self._vehicles = t, [], [], [], [], []
        if window is None:
            return None
        self.last_window = window
        if self.reference is None:
            self.reference = window
            return None
        thresholds = self.config.thresholds.model_dump()
        changes = {f: abs(window[f] - self.reference[f]) / max(abs(self.reference[f]), 1e-12) for f in FEATURES}
        fired = {f: c for f, c in changes.items() if c > thresholds[f]}
        if not fired or t - self._last_fire < self.config.cooldown_s:
            return None
        feature = max(fired, key=lambda f: fired[f] / thresholds[f])
        det = Detection(t, feature, changes[feature], window, self.reference)
        self.detections.append(det)
        self._last_fire = t
        self.reference = window  # the new regime is the reference from now on
        return det

    def _summarise(self, span_s: float) -> dict[str, float] | None:
        n = len(self._demand)
        if n < self.config.min_tasks:
            return None
        vehicles = float(np.mean(self._vehicles))
        return {
            "demand": float(np.mean(self._demand)),
            "data": float(np.mean(self._data)),
            "arrival_rate": n / (span_s * max(vehicles, 1.0)),
            "capacity": float(np.mean(self._capacity)),
            "vehicles": vehicles,
            "latency": float(np.mean(self._latency)),
        }

    def state(self) -> dict:
        return {"window_s": self.config.window_s, "thresholds": self.config.thresholds.model_dump(),
                "reference": self.reference, "last_window": self.last_window,
                "detections": [{"t": d.t, "feature": d.feature, "change": d.change} for d in self.detections]}


# ---- judged against what really changed (docs/RESULTS.md) -----------------------------------------
OUTAGE_FEATURES = frozenset({"capacity"})  # an outage changes one RSU's rate, nothing else


@dataclass(frozen=True)
class Change:
    kind: str  # "phase change" | "outage start" | "outage end"
    t: float
    features: frozenset[str] = frozenset()  # the detector features it moves: a detection of these may be credited


@dataclass(frozen=True)
class Judged:
    delays: dict[Change, float | None]  # each change: detection delay (s), None when missed
    false_alarms: list[float]  # detection times no change explains (or a second one for the same change)


def true_changes(sc: Scenario, seed: int) -> list[Change]:
    """What shifted in a run of `sc` with `seed`, in time order: each phase after the first starts, and each
    unannounced outage (drawn from the run's own stream) starts and ends."""
    out = [Change("phase change", p.start_s, _moved(phase_features(sc, prev), phase_features(sc, p)))
           for prev, p in itertools.pairwise(sc.phases)]
    for o in draw_outages(sc, seed):
        out += [Change("outage start", o.start_s, OUTAGE_FEATURES), Change("outage end", o.end_s, OUTAGE_FEATURES)]
    return sorted(out, key=lambda c: c.t)


def oracle_trigger_times(sc: Scenario, seed: int) -> list[float]:
    """When `dt-oracle` triggers the twin: each phase start after the first and each outage's start (not its
    end), taken at the first tick boundary at or after it like any scheduled trigger (`twinloop.schedule`)."""
    return [c.t for c in true_changes(sc, seed) if c.kind != "outage end"]


def phase_features(sc: Scenario, phase: Phase) -> dict[str, float]:
    """The expected value of each detector feature a phase sets (its definition, not a run): latency is left
    out, being the outcome of every change and of the agents' learning alike."""
    weights = np.array(phase.weights) / sum(phase.weights)
    templates = sc.tasks.templates
    return {
        "demand": phase.demand_multiplier * float(weights @ [t.demand_mean for t in templates]),
        "data": phase.data_multiplier * float(weights @ [t.data_mean for t in templates]),
        "arrival_rate": 1.0 / phase.arrival_mean_s,
        "capacity": sum(phase.server_rates_hz.get(i, s.rate_hz) for i, s in enumerate(sc.servers)),
        "vehicles": float(phase.vehicles),
    }


def _moved(before: dict[str, float], after: dict[str, float]) -> frozenset[str]:
    return frozenset(f for f in before if not math.isclose(before[f], after[f], rel_tol=1e-9))


def judge_detections(changes: list[Change], detections: Sequence[tuple[float, str]], horizon_s: float,
                     match_features: bool = False) -> Judged:
    """Each detection (time, feature that fired) explains the latest change at most `horizon_s` before it
    (match_features: the latest of those that moves its feature); the first detection of a change gives its
    delay, any other detection is a false alarm."""
    delays: dict[Change, float | None] = dict.fromkeys(changes)
    false_alarms = []
    for t, feature in sorted(detections):
        before = [c for c in changes if c.t <= t <= c.t + horizon_s and (not match_features or feature in c.features)]
        if before and delays[before[-1]] is None:
            delays[before[-1]] = t - before[-1].t
        else:
            false_alarms.append(t)
    return Judged(delays, false_alarms)


def random_detection_chances(changes: list[Change], features: Sequence[str], duration_s: float, horizon_s: float,
                             match_features: bool = False) -> dict[Change, float]:
    """Per change, the chance that a random detector finds it under `judge_detections`' rule: the run's own
    alarms (their features kept, one per entry of `features`), each at a time drawn uniformly over [0,
    duration_s] independently. An alarm credits a change when it falls in its credit span (from the change up to
    horizon_s later, the next change it could be credited to or the run's end), so the chance is exact:
    1 - prod over alarms of (1 - span / duration)."""
    return {c: 1.0 - math.prod(1.0 - _credit_span(changes, i, f, duration_s, horizon_s, match_features) / duration_s
                               for f in features)
            for i, c in enumerate(changes)}


def _credit_span(changes: list[Change], i: int, feature: str, duration_s: float, horizon_s: float,
                 match_features: bool) -> float:
    """How long after changes[i] a detection of `feature` is credited to it (0: never): until horizon_s later,
    the next change (in list order, as judge_detections takes the latest) that would take it instead, or the end."""
    def takes(c: Change) -> bool:
        return not match_features or feature in c.features

    c = changes[i]
    if not takes(c):
        return 0.0
    end = min([c.t + horizon_s, duration_s, *(n.t for n in changes[i + 1:] if takes(n))])
    return max(0.0, end - c.t)
