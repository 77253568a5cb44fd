"""The estimated twin (`twin.knowledge: estimated`): the world the twin simulates, built only from what the physical
side emits, never from the scenario's parameters.

The physical world records, every tick, what an operator of the real system could observe (`ObservationWindow`,
the last `twin.estimate_window_s` simulated seconds): the vehicles present, the tasks they generated (count, CPU
cycles, input size, template), and per RSU the cycles it completed and the time it was busy. A snapshot carries
their sums (`ObservedTotals`); `estimate_world` turns them into the twin's parameters:

* arrival mean = vehicle-seconds / tasks (a Poisson rate per vehicle, over the window);
* task mix = each template's share of the tasks; demand and data multipliers = the observed cycles (bits) over the
  templates' nominal means of the very tasks drawn (the floor's truncation is not undone);
* each RSU's service rate = cycles completed / seconds busy (exact while it was busy at one rate; a window that
  spans a rate change blends the two);
* the fleet size and positions are Phi's own (observed); the vehicles' speed factor is not estimated (1).

An empty window (no task yet; an RSU never busy in it) falls back to a stated prior: the scenario's warm-up
arrival mean, task mix and multipliers of 1, the RSU's nominal rate; `WorldParameters.priors` names each one used.
Numpy only: the PT (services) records the same window with the same code.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from twinloop.scenario import Scenario


@dataclass(frozen=True)
class ObservedTotals:
    """What the physical side emitted over the window, summed (a snapshot's `observed`)."""

    seconds: float  # simulated seconds the window covers
    vehicle_seconds: float
    tasks: int
    demand_cycles: float
    data_bits: float
    nominal_demand_cycles: float  # the drawn tasks' templates' mean cycles, summed
    nominal_data_bits: float
    template_counts: list[int]
    completed_cycles: list[float]  # per RSU
    busy_s: list[float]  # per RSU


class ObservationWindow:
    """The last `window_s` simulated seconds of observations, one row per tick (bounded: window_s / step_s)."""

    def __init__(self, sc: Scenario):
        self.templates = sc.tasks.templates
        self.nominal_demand = np.array([t.demand_mean for t in self.templates])
        self.nominal_data = np.array([t.data_mean for t in self.templates])
        self.rows: deque[tuple] = deque(maxlen=max(1, math.ceil(sc.twin.estimate_window_s / sc.step_s - 1e-9)))
        self.step_s = sc.step_s

    def record(self, vehicles: int, template: np.ndarray, demand: np.ndarray, data: np.ndarray,
               completed: np.ndarray, busy_s: np.ndarray) -> None:
        """One tick: the vehicles present, its tasks' templates, cycles and bits, each RSU's work."""
        counts = np.bincount(template, minlength=len(self.templates))
        self.rows.append((vehicles, len(template), float(demand.sum()), float(data.sum()),
                          float(self.nominal_demand[template].sum()), float(self.nominal_data[template].sum()),
                          counts, completed.copy(), busy_s.copy()))

    def export(self) -> list[list]:
        """The rows as plain values (a checkpoint's: no replay can recompute the RSUs' work)."""
        return [[v, n, d, b, nd, nb, c.tolist(), w.tolist(), u.tolist()] for v, n, d, b, nd, nb, c, w, u in self.rows]

    def load(self, rows: list[list]) -> None:
        """The window as `export` left it."""
        self.rows.clear()
        for v, n, d, b, nd, nb, c, w, u in rows:
            self.rows.append((int(v), int(n), float(d), float(b), float(nd), float(nb), np.array(c, dtype=np.int64),
                              np.array(w, dtype=np.float64), np.array(u, dtype=np.float64)))

    def totals(self) -> ObservedTotals:
        rows = list(self.rows)
        if not rows:
            return ObservedTotals(0.0, 0.0, 0, 0.0, 0.0, 0.0, 0.0, [0] * len(self.templates), [], [])
        return ObservedTotals(
            seconds=len(rows) * self.step_s, vehicle_seconds=sum(r[0] for r in rows) * self.step_s,
            tasks=sum(r[1] for r in rows), demand_cycles=math.fsum(r[2] for r in rows),
            data_bits=math.fsum(r[3] for r in rows), nominal_demand_cycles=math.fsum(r[4] for r in rows),
            nominal_data_bits=math.fsum(r[5] for r in rows),
            template_counts=np.sum([r[6] for r in rows], axis=0).astype(int).tolist(),
            completed_cycles=np.sum([r[7] for r in rows], axis=0).tolist(),
            busy_s=np.sum([r[8] for r in rows], axis=0).tolist(),
        )  # fmt: skip


def server_work(load_before: np.ndarray, load_after: np.ndarray, rate_hz: np.ndarray,
                step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Each RSU's cycles completed in a tick's drain and the seconds it was busy doing so."""
    completed = load_before - load_after
    with np.errstate(divide="ignore", invalid="ignore"):
        busy = np.where(rate_hz > 0, np.minimum(step_s, load_before / rate_hz), np.where(load_before > 0, step_s, 0))
    return completed, busy


@dataclass
class WorldParameters:
    """The parameters of the world a twin simulates (Phi's true ones, or estimated), and which estimates fell back
    to their prior."""

    arrival_mean_s: float
    weights: list[float]
    demand_multiplier: float
    data_multiplier: float
    server_rate_hz: list[float]
    priors: list[str] = field(default_factory=list)

    def errors(self, truth: dict[str, float | list[float]]) -> dict[str, dict]:
        """Per parameter: the estimate, the truth and the relative error (RSU rates: the mean absolute one)."""
        out = {}
        for name in ("arrival_mean_s", "demand_multiplier", "data_multiplier"):
            est, true = getattr(self, name), float(truth[name])
            out[name] = {"estimate": est, "truth": true, "relative_error": est / true - 1.0}
        est, true = np.array(self.server_rate_hz), np.array(truth["server_rate_hz"], dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.where(true > 0, np.abs(est / true - 1.0), np.nan)
        out["server_rate_hz"] = {"estimate": est.tolist(), "truth": true.tolist(),
                                 "relative_error": float(np.nanmean(rel)) if np.isfinite(rel).any() else math.nan}
        return out


def estimate_world(sc: Scenario, seen: ObservedTotals) -> WorldParameters:
    """The twin's parameters from the window's observations (module docstring), priors where it holds none."""
    priors = []
    if seen.tasks > 0 and seen.vehicle_seconds > 0:
        arrival_mean_s = seen.vehicle_seconds / seen.tasks
        weights = [c / seen.tasks for c in seen.template_counts]
        demand = seen.demand_cycles / seen.nominal_demand_cycles
        data = seen.data_bits / seen.nominal_data_bits
    else:
        priors += ["arrival_mean_s", "weights", "demand_multiplier", "data_multiplier"]
        arrival_mean_s, weights, demand, data = sc.phases[0].arrival_mean_s, list(sc.phases[0].weights), 1.0, 1.0
    rates = []
    nominal = [s.rate_hz for s in sc.servers]
    for j, nominal_hz in enumerate(nominal):
        busy = seen.busy_s[j] if j < len(seen.busy_s) else 0.0
        if busy > 0:
            rates.append(seen.completed_cycles[j] / busy)
        else:
            rates.append(nominal_hz)
            priors.append(f"server_rate_hz[{j}]")
    return WorldParameters(arrival_mean_s, weights, demand, data, rates, priors)
