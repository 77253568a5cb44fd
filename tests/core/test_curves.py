"""twinloop.curves: learning statistics sampled at a bounded rate, summarised per phase, written for TensorBoard."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from twinloop.curves import (
    LearningCurve,
    LearningStep,
    read_csv,
    write_csv,
    write_run_curves,
    write_tensorboard,
)


def _curve() -> LearningCurve:
    curve = LearningCurve(period_s=10.0)
    curve.add(1.0, LearningStep.of({"td_loss": np.array([1.0, 3.0])}, np.array([-2.0])))
    curve.add(9.5, LearningStep.of({"td_loss": np.array([5.0])}, np.array([-4.0, -6.0])))
    curve.add(10.5, LearningStep.of({}, np.array([-1.0])))  # a tick whose agents were not ready yet: no update
    curve.add(25.0, LearningStep.of({"td_loss": np.array([2.0]), "mean_q": np.array([-7.0])}, np.array([])))
    return curve


def test_the_steps_of_several_hosts_add_up_to_one_curve() -> None:
    one, two = LearningCurve(), LearningCurve()
    a, b = LearningStep.of({"td_loss": np.array([1.0])}, np.array([-1.0])), LearningStep.of({"td_loss": np.array(
        [2.0, 4.0])}, np.array([-3.0]))
    one.add(3.0, a)
    one.add(3.0, b)
    two.add(3.0, a.plus(b))
    one.close()
    two.close()
    assert one.points == two.points and one.points[0].means() == {"td_loss": 7.0 / 3, "reward": -2.0}


def test_a_point_holds_the_means_of_its_window() -> None:
    curve = _curve()
    curve.close()
    assert [(p.t_end, p.updates, p.outcomes) for p in curve.points] == [(10.0, 3, 3), (20.0, 0, 1), (30.0, 1, 0)]
    assert curve.points[0].means() == {"td_loss": 3.0, "reward": -4.0}
    assert curve.points[1].means() == {"reward": -1.0} and curve.points[2].means() == {"td_loss": 2.0, "mean_q": -7.0}


def test_a_long_curve_keeps_its_whole_span_in_bounded_memory() -> None:
    curve = LearningCurve(period_s=1.0, max_points=8)
    for t in range(100):
        curve.add(t + 0.5, LearningStep.of({"td_loss": np.array([float(t)])}, np.array([-1.0])))
    curve.close()
    assert len(curve.points) <= 8 and curve.period_s > 1.0
    assert 99.5 <= curve.points[-1].t_end < 99.5 + curve.period_s and sum(p.updates for p in curve.points) == 100
    assert sum(p.sums["td_loss"] for p in curve.points) == sum(range(100))  # nothing lost in the merges


def test_the_summary_is_per_phase() -> None:
    summary = _curve().summary([0.0, 15.0], ["warmup", "phase1"])
    assert summary["warmup"] == {"updates": 3, "td_loss": 3.0, "reward": -4.0}
    assert summary["phase1"] == {"updates": 1, "td_loss": 2.0, "mean_q": -7.0, "reward": -1.0}  # windows ending in it


def test_curves_csv_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "curves.csv"
    write_csv({"dt-k1/seed1/physical": _curve()}, path)
    series = read_csv(path)["dt-k1/seed1/physical"]
    assert series["td_loss"] == ([10.0, 30.0], [3.0, 2.0]) and series["reward"] == ([10.0, 20.0], [-4.0, -1.0])


def test_tensorboard_reads_back_what_was_written(tmp_path: Path) -> None:
    logdir = write_tensorboard(_curve(), tmp_path / "physical")
    events = EventAccumulator(str(logdir))
    events.Reload()
    assert set(events.Tags()["scalars"]) == {"learning/updates", "learning/td_loss", "learning/mean_q", "reward/mean"}
    loss = events.Scalars("learning/td_loss")
    assert [(e.step, e.value) for e in loss] == [(10, 3.0), (30, 2.0)]
    assert [e.value for e in events.Scalars("reward/mean")] == [-4.0, -1.0]


def test_a_grid_without_learning_writes_no_curves(tmp_path: Path) -> None:
    assert write_run_curves(tmp_path, {}) == [] and not list(tmp_path.iterdir())
    assert write_run_curves(tmp_path, {("online", 1): {"physical": _curve()}}) == ["curves.csv", "tensorboard/"]
    assert (tmp_path / "tensorboard" / "online-seed1" / "physical").is_dir()
