"""Training curves: what each learning step reports, sampled at a bounded rate, summarised and written as
TensorBoard event files.

A learning policy's `learn(slots)` returns its per-update statistics, one value per agent that took a step
(D3QN: td_loss, mean_q, temperature, replay_size; a plug-in: whatever it names). The agent side adds the rewards
of the outcomes it stored. A `LearningCurve` keeps one point per `period_s` simulated seconds: each statistic's
mean over that window's updates, the number of updates, and the mean reward. Memory is bounded: past
`max_points` two neighbouring points merge into one (the period doubles), so a curve of any length keeps its
whole span. Windows lie on one grid of simulated time, so the steps of several processes (the vehicle hosts of a
deployment, each reporting its tick's `LearningStep`) add up into the one curve of the run.
`write_tensorboard` writes TensorBoard's own event files (the `tensorboard` package, no torch: the orchestrator
writes them too).
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CURVE_PERIOD_S = 10.0  # one point per 10 simulated seconds: 350 over the reference's 3500 s
CURVE_POINTS_MAX = 2048
STATS_MAX = 16  # statistics one policy may report (what a plug-in names is not ours to trust with memory)
STAT_NAME = re.compile(r"[A-Za-z0-9_.-]{1,32}")
CSV_FILE = "curves.csv"
TENSORBOARD_DIR = "tensorboard"


@dataclass(frozen=True)
class LearningStep:
    """One tick's learning on one agent side: its updates, per statistic the sum over them, its rewards' count and
    sum (what a vehicle host reports with a tick's outcomes; sums, so that hosts add up)."""

    updates: int = 0
    sums: dict[str, float] = field(default_factory=dict)
    outcomes: int = 0
    reward_sum: float = 0.0

    @classmethod
    def of(cls, stats: dict[str, np.ndarray], rewards: np.ndarray) -> LearningStep:
        """From a policy's `learn` answer: a statistic whose name is not a plain name (`STAT_NAME`) or whose sum is
        not finite is left out of the curve (it is monitoring: a policy's odd value must not stop a run)."""
        sums = {name: float(np.sum(v, dtype=np.float64)) for name, v in stats.items() if STAT_NAME.fullmatch(name)}
        return cls(max((len(v) for v in stats.values()), default=0),
                   dict(list((k, v) for k, v in sums.items() if np.isfinite(v))[:STATS_MAX]),
                   len(rewards), float(np.sum(rewards, dtype=np.float64)))

    def plus(self, other: LearningStep) -> LearningStep:
        sums = {k: self.sums.get(k, 0.0) + other.sums.get(k, 0.0) for k in self.sums.keys() | other.sums.keys()}
        return LearningStep(self.updates + other.updates, sums, self.outcomes + other.outcomes,
                            self.reward_sum + other.reward_sum)


@dataclass
class CurvePoint:
    t_end: float  # simulated seconds at the end of the window
    updates: int  # learning steps in the window (one per agent per step)
    outcomes: int  # rewards in the window
    sums: dict[str, float] = field(default_factory=dict)  # per statistic, over the updates
    reward_sum: float = 0.0

    def means(self) -> dict[str, float]:
        out = {name: total / self.updates for name, total in self.sums.items()} if self.updates else {}
        return out | ({"reward": self.reward_sum / self.outcomes} if self.outcomes else {})

    def merged(self, later: CurvePoint) -> CurvePoint:
        sums = {k: self.sums.get(k, 0.0) + later.sums.get(k, 0.0) for k in self.sums.keys() | later.sums.keys()}
        return CurvePoint(later.t_end, self.updates + later.updates, self.outcomes + later.outcomes, sums,
                          self.reward_sum + later.reward_sum)


class LearningCurve:
    """One process's learning statistics over simulated time (module docstring)."""

    def __init__(self, period_s: float = CURVE_PERIOD_S, max_points: int = CURVE_POINTS_MAX):
        self.period_s, self.max_points = period_s, max_points
        self.points: list[CurvePoint] = []
        self._open: CurvePoint | None = None

    @property
    def empty(self) -> bool:
        return not self.points and self._open is None

    def add(self, t: float, step: LearningStep) -> None:
        """One tick's learning step, at the tick's simulated time `t`."""
        point = self._window(t)
        point.updates += step.updates
        for name, total in step.sums.items():
            if name in point.sums or len(point.sums) < STATS_MAX:
                point.sums[name] = point.sums.get(name, 0.0) + total
        point.outcomes += step.outcomes
        point.reward_sum += step.reward_sum

    def _window(self, t: float) -> CurvePoint:
        if self._open is not None and t <= self._open.t_end:
            return self._open
        self.close()
        end = (np.floor(t / self.period_s) + 1) * self.period_s
        self._open = CurvePoint(float(end), 0, 0)
        return self._open

    def close(self) -> None:
        """Keep the open window's point (the end of a run)."""
        if self._open is None:
            return
        self.points.append(self._open)
        self._open = None
        if len(self.points) > self.max_points:  # halve the resolution: pairs of neighbours become one point
            pairs = zip(self.points[0::2], self.points[1::2], strict=False)
            merged = [a.merged(b) for a, b in pairs]
            self.points = merged + (self.points[-1:] if len(self.points) % 2 else [])
            self.period_s *= 2

    def total(self) -> dict[str, float]:
        """Over the whole curve: its updates, each statistic's mean over them and the mean reward."""
        return self.summary([-np.inf], ["all"])["all"]

    def summary(self, phase_starts: list[float], phase_names: list[str]) -> dict[str, dict[str, float]]:
        """Per phase: its updates and the mean of every statistic over them, and the mean reward (run.json)."""
        self.close()
        out = {}
        for i, name in enumerate(phase_names):
            lo, hi = phase_starts[i], phase_starts[i + 1] if i + 1 < len(phase_starts) else np.inf
            inside = [p for p in self.points if lo < p.t_end <= hi]
            total = CurvePoint(hi, 0, 0)
            for p in inside:
                total = total.merged(p)
            out[name] = {"updates": total.updates, **{k: round(v, 6) for k, v in total.means().items()}}
        return out


def write_csv(curves: dict[str, LearningCurve], path: Path) -> None:
    """Every curve's points, one row per (source, point, statistic): what `twinloop view` draws."""
    with Path(path).open("w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["source", "t_end", "updates", "stat", "value"])
        for source, curve in curves.items():
            curve.close()
            for p in curve.points:
                for stat, value in p.means().items():
                    out.writerow([source, f"{p.t_end:g}", p.updates, stat, repr(value)])


def read_csv(path: Path) -> dict[str, dict[str, tuple[list[float], list[float]]]]:
    """source -> statistic -> (t_end, value) series, from `write_csv`'s file."""
    out: dict[str, dict[str, tuple[list[float], list[float]]]] = {}
    with Path(path).open(newline="") as fh:
        for row in csv.DictReader(fh):
            ts, vs = out.setdefault(row["source"], {}).setdefault(row["stat"], ([], []))
            ts.append(float(row["t_end"]))
            vs.append(float(row["value"]))
    return out


def write_run_curves(out_dir: Path, runs: dict[tuple[str, int], dict[str, LearningCurve]]) -> list[str]:
    """A grid's curves: curves.csv (source `<method>/seed<s>/<curve>`) and one TensorBoard run per curve under
    tensorboard/<method>-seed<s>/<curve>; the outputs written (none without a learning run)."""
    flat = {f"{m}/seed{s}/{name}": c for (m, s), curves in sorted(runs.items()) for name, c in curves.items()}
    if not flat:
        return []
    write_csv(flat, Path(out_dir) / CSV_FILE)
    for (method, seed), curves in runs.items():
        for name, curve in curves.items():
            write_tensorboard(curve, Path(out_dir) / TENSORBOARD_DIR / f"{method}-seed{seed}" / name)
    return [CSV_FILE, f"{TENSORBOARD_DIR}/"]


def write_tensorboard(curve: LearningCurve, logdir: Path) -> Path:
    """The curve as TensorBoard scalars under `logdir` (`tensorboard --logdir` its parent): `learning/<stat>`,
    `learning/updates` and `reward/mean`, at step = the window's end in whole simulated seconds. The event file is
    TensorBoard's own (`EventFileWriter`, scalar summaries: what torch's SummaryWriter writes too)."""
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.compat.proto.summary_pb2 import Summary
    from tensorboard.summary.writer.event_file_writer import EventFileWriter

    curve.close()
    logdir.mkdir(parents=True, exist_ok=True)
    writer = EventFileWriter(str(logdir))
    try:
        for p in curve.points:
            values = {"learning/updates": float(p.updates)}
            values |= {("reward/mean" if k == "reward" else f"learning/{k}"): v for k, v in p.means().items()}
            summary = Summary(value=[Summary.Value(tag=tag, simple_value=v) for tag, v in values.items()])
            writer.add_event(Event(wall_time=0.0, step=round(p.t_end), summary=summary))
    finally:
        writer.close()
    return logdir
