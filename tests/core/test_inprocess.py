"""twinloop.inprocess: one method on the in-process engine (online checkpoint, then offline; detection and a
paused physical side through the twin protocol)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from twinloop.checkpoint import load_agents, pack
from twinloop.engine import Engine
from twinloop.inprocess import WarmupCheckpoint, run_method
from twinloop.methods import parse_method
from twinloop.scenario import ScenarioError, load_scenario, parse_scenario, with_overrides

torch.set_num_threads(1)  # tiny matmuls; the machine is shared


def _grid_scenario(scale: float):
    data = load_scenario("reference").scaled(scale).model_dump()
    data["mobility"]["backend"] = "grid-walk"
    data["agent"].update(hidden=32, head_hidden=16, buffer_size=64, batch_size=4, learning_starts=4)
    return parse_scenario(data)


def test_online_checkpoint_then_offline_from_the_next_seed(tmp_path: Path) -> None:
    sc = _grid_scenario(0.02)  # 70 simulated seconds, up to 65 vehicles
    with pytest.raises(ScenarioError, match="checkpoint"):
        run_method(sc, parse_method("offline"), 1)
    online = run_method(sc, parse_method("online"), 1, checkpoint_dir=tmp_path)
    assert online.events == [] and online.twin == [] and online.wall_s > 0
    agents, meta = load_agents(tmp_path / "online-seed1.msgpack")
    assert meta["seed"] == 1 and meta["time_s"] == pytest.approx(sc.duration_s)
    assert set(agents) == {f"veh{i:04d}" for i in range(65)}  # every vehicle ever, also those that left
    assert max(st["updates"] for st in agents.values()) > 0
    with pytest.raises(FileNotFoundError, match="online-seed2"):
        run_method(sc, parse_method("offline"), 1, checkpoint_dir=tmp_path)  # seed 1 deploys seed 2's agents
    assert not (tmp_path / "online-seed1-warmup.msgpack").exists()  # only where an offline-warmup deploys it
    run_method(sc, parse_method("online"), 2, checkpoint_dir=tmp_path, warmup_agents=True)

    offline = run_method(sc, parse_method("offline"), 1, checkpoint_dir=tmp_path)
    assert len(offline.records) == len(online.records)  # same tasks (vehicle streams do not depend on actions)
    assert [(r.sim_time, r.vehicle, r.demand_cycles) for r in offline.records] == \
        [(r.sim_time, r.vehicle, r.demand_cycles) for r in online.records]
    assert [r.action for r in offline.records] != [r.action for r in online.records]
    again = run_method(sc, parse_method("offline"), 1, checkpoint_dir=tmp_path)
    assert [r.action for r in again.records] == [r.action for r in offline.records]
    reference = run_method(sc, parse_method("offline-reference"), 1, checkpoint_dir=tmp_path)
    assert [r.task_id for r in reference.records] == [r.task_id for r in offline.records]
    assert [r.action for r in reference.records] != [r.action for r in offline.records]  # at tau_start, not tau_min

    warmup_agents, warmup_meta = load_agents(tmp_path / "online-seed2-warmup.msgpack")
    assert set(warmup_agents) == {f"veh{i:04d}" for i in range(45)} and warmup_meta["phase"] == 0
    warmup = run_method(sc, parse_method("offline-warmup"), 1, checkpoint_dir=tmp_path)
    assert [r.task_id for r in warmup.records] == [r.task_id for r in offline.records]
    assert [r.action for r in warmup.records] != [r.action for r in offline.records]  # other weights
    assert "physical" not in warmup.curves  # frozen: no learning step
    learning = run_method(sc, parse_method("offline-learning"), 1, checkpoint_dir=tmp_path)
    assert [r.action for r in learning.records] != [r.action for r in offline.records]  # its own temperature
    assert "physical" in learning.curves  # the warm start learns on


@pytest.mark.parametrize("later_vehicles", [65, 40])  # newcomers join at the boundary / the latest leave there
def test_the_warmup_checkpoint_holds_every_warmup_agent_as_its_last_tick_left_it(tmp_path: Path,
                                                                                  later_vehicles: int) -> None:
    sc = with_overrides(_grid_scenario(0.1), {"phases.1.vehicles": later_vehicles})  # warm-up: 50 s, 45 vehicles
    engine = Engine(sc, 1)
    engine.keep_removed_agents = True
    engine.before_tasks.append(WarmupCheckpoint(tmp_path / "warmup.msgpack"))
    last: dict[str, bytes] = {}  # every agent after each warm-up tick: the last one's stays

    def after_warmup_tick(e: Engine, records: list) -> None:
        if e.phase == 0:
            last.update({vid: pack(e.agents.export_state(vid)) for vid in e.agents.slot_of})

    engine.after_tick.append(after_warmup_tick)
    try:
        engine.run_until(sc.phases[1].start_s + 5.0)
        agents, meta = load_agents(tmp_path / "warmup.msgpack")
        assert meta["time_s"] == pytest.approx(sc.phases[1].start_s) and meta["phase"] == 0
        assert set(agents) == set(last) == {f"veh{i:04d}" for i in range(45)}
        assert {vid: pack(state) for vid, state in agents.items()} == last
        assert max(state["updates"] for state in agents.values()) > 0  # trained in the warm-up
        assert len(engine.removed_agents) == 45 - min(45, later_vehicles)
    finally:
        engine.close()


@pytest.mark.slow  # a 350 s grid run with twin jobs (~14 s): `make test`, not the inner loop
def test_dt_detect_triggers_the_twin_at_the_tick_after_each_detection() -> None:
    data = _grid_scenario(0.1).model_dump()  # 350 simulated seconds: phases at 50, 150, 250 s
    data["detector"].update(window_s=10.0, cooldown_s=30.0, min_tasks=10)
    sc = parse_scenario(data)
    out = run_method(sc, parse_method("dt-detect"), 1, time_scale=0.1)
    detected = [e for e in out.events if e["kind"] == "detected"]
    triggers = [e for e in out.events if e["kind"] in ("trigger", "skipped")]
    assert detected and len(triggers) == len(detected)
    for det, trig in zip(detected, triggers, strict=True):
        assert trig["time_s"] == pytest.approx(det["time_s"] + sc.step_s) or trig["kind"] == "skipped"
    assert any(50.0 <= d["time_s"] < 70.0 for d in detected)  # phase 1 (more vehicles, other tasks) is seen
    assert [e["kind"] for e in out.events].count("sync") == len(out.twin) > 0
    again = run_method(sc, parse_method("dt-detect"), 1, time_scale=0.1)
    assert again.events == out.events and [r.action for r in again.records] == [r.action for r in out.records]


def test_a_paused_physical_side_takes_each_sync_at_its_triggers_tick() -> None:
    sc = _grid_scenario(0.02)
    runs = {mode: run_method(with_overrides(sc, {"twin.physical_while_training": mode}), parse_method("dt-k1"), 1,
                             time_scale=0.02) for mode in ("runs", "paused")}
    paused = [(e["kind"], e["time_s"]) for e in runs["paused"].events]
    triggers = [t for kind, t in paused if kind == "trigger"]
    assert triggers and paused == [(kind, t) for t in triggers for kind in ("trigger", "sync")]
    delay = 500.0 * 0.02 / sc.twin.speedup  # T_DT scaled, over the speedup
    ran = [(e["kind"], e["time_s"]) for e in runs["runs"].events]
    assert ran[:2] == [("trigger", triggers[0]), ("sync", pytest.approx(triggers[0] + delay, abs=sc.step_s))]
    first_sync = [r for r in runs["paused"].records if r.sim_time >= triggers[0]]
    assert first_sync and [r.action for r in first_sync] != \
        [r.action for r in runs["runs"].records if r.sim_time >= triggers[0]]  # the trained agents act at once


def test_an_estimated_twins_jobs_record_each_estimate_against_the_truth() -> None:
    sc = with_overrides(_grid_scenario(0.05), {"twin.knowledge": "estimated", "twin.estimate_window_s": 20.0})
    out = run_method(sc, parse_method("dt-k1"), 1, time_scale=0.05)
    assert len(out.twin) == 3  # a job per phase after the warm-up, each with what it estimated
    for job in out.twin:
        est = job.estimates
        assert set(est) == {"arrival_mean_s", "demand_multiplier", "data_multiplier", "server_rate_hz", "priors"}
        assert est["arrival_mean_s"]["truth"] in [p.arrival_mean_s for p in sc.phases]
        assert abs(est["arrival_mean_s"]["relative_error"]) < 0.5 and len(est["server_rate_hz"]["estimate"]) == 16
        assert job.prediction["tasks"] > 0 and job.prediction["window_s"] == sc.twin.predict_window_s  # 5 s
    oracle = run_method(_grid_scenario(0.05), parse_method("dt-k1"), 1, time_scale=0.05)
    assert all(job.estimates == {} for job in oracle.twin)  # an oracle twin estimates nothing
    assert [r.latency_s for r in oracle.records] != [r.latency_s for r in out.records]  # another twin world
