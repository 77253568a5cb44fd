"""The discrete-time engine: determinism, vehicle count, on-road tasks, physics per tick, snapshots."""

from __future__ import annotations

import inspect
import os
import subprocess
import sys
import textwrap
from dataclasses import fields

import numpy as np
import pytest
import torch
from helpers import grid_scenario

from twinloop import physics
from twinloop.agent import AgentPool
from twinloop.engine import Engine, Snapshot
from twinloop.inprocess import run_method
from twinloop.methods import parse_method
from twinloop.scenario import Scenario, load_scenario, parse_scenario

torch.set_num_threads(1)  # tiny matmuls; the machine is shared


def key(records) -> list[tuple]:
    return [(r.sim_time, r.vehicle, r.action, r.latency_s) for r in records]


def run_grid(sc: Scenario, seed: int, t_end: float, **kw) -> Engine:
    e = Engine(sc, seed, **kw)
    try:
        e.run_until(t_end)
    finally:
        e.close()
    return e


# ---- seeds ----------------------------------------------------------------------------------------------


# ---- determinism ------------------------------------------------------------------------------------------


def test_grid_walk_runs_are_deterministic() -> None:
    sc = grid_scenario()
    r1 = run_grid(sc, 7, 60.0).records
    r2 = run_grid(sc, 7, 60.0).records
    assert len(r1) > 100
    assert key(r1) == key(r2)
    assert [r.task_id for r in r1] == list(range(len(r1)))
    r3 = run_grid(sc, 8, 60.0).records
    assert key(r3) != key(r1)
    assert {r.action for r in r1} - {0}  # some tasks are offloaded
    assert all(np.isfinite(r.latency_s) and r.latency_s > 0 for r in r1)
    assert all(r.sim_time <= 60.0 + 1e-9 for r in r1)


def _digest(records) -> str:
    import hashlib

    rows = [(r.sim_time, r.vehicle, r.task_id, r.action, r.latency_s, r.demand_cycles) for r in records]
    return f"{len(rows)} {hashlib.sha256(repr(rows).encode()).hexdigest()}"


_SUMO_RUN = textwrap.dedent("""
    import sys
    import torch
    torch.set_num_threads(1)
    from twinloop.inprocess import run_method
    from twinloop.methods import parse_method
    from twinloop.scenario import load_scenario
    res = run_method(load_scenario("reference").scaled(0.02), parse_method("online"), int(sys.argv[1]))
""") + inspect.getsource(_digest) + "print(_digest(res.records))\n"


def test_sumo_online_runs_identical_in_separate_processes() -> None:
    """Real SUMO 'online' twice, in two processes (libsumo holds one simulation per process; each process has
    its own PYTHONHASHSEED): identical per-task records. One run is a subprocess, the other this process."""
    proc = subprocess.Popen([sys.executable, "-c", _SUMO_RUN, "3"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONHASHSEED": "12345"})
    try:
        here = _digest(run_method(load_scenario("reference").scaled(0.02), parse_method("online"), 3).records)
        out, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-3000:]
    there = out.strip().splitlines()[-1]
    assert int(here.split()[0]) > 100
    assert here == there


# ---- vehicles and the road ---------------------------------------------------------------------------------


# ---- one tick's physics --------------------------------------------------------------------------------------


def test_tick_latencies_queue_in_vehicle_order() -> None:
    sc = grid_scenario(small_agent=True)
    e = Engine(sc, 11)
    captured = {}

    def hook(eng: Engine) -> None:
        captured["server_load"] = eng.server_load.copy()
        captured["fleet_load"] = eng.fleet.load.copy()

    e.before_tasks.append(hook)
    server_xy = np.array([[s.x, s.y] for s in sc.servers])
    checked = offloaded_same_server = 0
    try:
        while e.t < 40.0:
            n = len(e.records)
            e.step()
            new = e.records[n:]
            if not new:
                continue
            server_load = captured["server_load"].copy()
            fleet_load = captured["fleet_load"].copy()
            used = []
            for r in new:
                k = e.fleet.ids.index(r.vehicle)
                pos = e.mobility.positions([r.vehicle])
                uplink = physics.rate_matrix(pos, server_xy, sc.channel)[0]
                expected = physics.task_latency(r.action, r.demand_cycles, r.data_bits, fleet_load[k],
                                                e.fleet.rate[k], server_load, e.server_rate, uplink)
                assert r.latency_s == pytest.approx(expected, rel=1e-9)
                if r.action == 0:
                    fleet_load[k] += r.demand_cycles
                else:
                    offloaded_same_server += r.action in used
                    used.append(r.action)
                    server_load[r.action - 1] += r.demand_cycles
                # the agent stored the negated latency as its reward
                slot = e.agents.slot(r.vehicle)
                p = (int(e.agents.buf_ptr[slot]) - 1) % sc.agent.buffer_size
                if r is [x for x in new if x.vehicle == r.vehicle][-1]:
                    assert e.agents.buf_r[slot, p] == pytest.approx(-r.latency_s, rel=1e-6)
                    assert e.agents.buf_a[slot, p] == r.action
                checked += 1
            np.testing.assert_allclose(e.server_load, server_load, rtol=1e-12)
            np.testing.assert_allclose(e.fleet.load, fleet_load, rtol=1e-12)
    finally:
        e.close()
    assert checked > 50
    assert offloaded_same_server > 0  # a later vehicle queued behind an earlier one at least once


def test_random_policy_engine_does_not_learn() -> None:
    sc = grid_scenario(small_agent=True)
    e = run_grid(sc, 3, 30.0, policy="random")
    assert not e.learning
    assert not isinstance(e.agents, AgentPool)
    acts = np.array([r.action for r in e.records])
    assert len(acts) > 30 and len(np.unique(acts)) > 5


# ---- snapshots -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def phase2_snapshot() -> tuple[Scenario, Snapshot, dict]:
    sc = grid_scenario(0.02, small_agent=True)
    e = Engine(sc, 4)
    try:
        e.run_until(35.0)  # phase 2: degraded servers, 60 vehicles
        snap = e.snapshot()
        engine_view = {
            "server_load": e.server_load.copy(), "server_rate": e.server_rate.copy(), "ids": list(e.fleet.ids),
            "rate": e.fleet.rate.copy(), "load": e.fleet.load.copy(), "t": e.t, "phase": e.phase,
            "pos": e.mobility.positions(e.fleet.ids),
            "online": {vid: e.agents.online[e.agents.slot(vid)].numpy().copy() for vid in e.fleet.ids},
        }
    finally:
        e.close()
    return sc, snap, engine_view


def test_snapshot_contents(phase2_snapshot) -> None:
    sc, snap, view = phase2_snapshot
    names = {f.name for f in fields(Snapshot)}
    assert names == {"time_s", "phase", "server_xy", "server_rate_hz", "server_load_cycles", "vehicles",
                     "arrival_mean_s", "weights", "demand_multiplier", "data_multiplier", "speed_factor", "agents",
                     "observed"}
    assert snap.observed is None  # an oracle twin's run records no observations
    assert snap.time_s == view["t"] and snap.phase == view["phase"] == 2
    np.testing.assert_array_equal(snap.server_load_cycles, view["server_load"])
    assert snap.server_load_cycles.sum() > 0
    np.testing.assert_array_equal(snap.server_rate_hz, view["server_rate"])
    assert snap.server_rate_hz[0] == sc.phases[2].server_rates_hz[0]
    np.testing.assert_array_equal(snap.server_xy, [[s.x, s.y] for s in sc.servers])
    ph = sc.phases[2]
    assert (snap.arrival_mean_s, snap.weights, snap.speed_factor) == (ph.arrival_mean_s, ph.weights, ph.speed_factor)
    assert (snap.demand_multiplier, snap.data_multiplier) == (ph.demand_multiplier, ph.data_multiplier)
    assert [v.vid for v in snap.vehicles] == view["ids"] and len(snap.vehicles) == 60
    assert set(snap.agents) == set(view["ids"])
    for k, v in enumerate(snap.vehicles):
        assert v.rate_hz == view["rate"][k] and v.load_cycles == view["load"][k]
        assert (v.x, v.y) == tuple(view["pos"][k])
        assert v.number == int(v.vid[3:])
        np.testing.assert_array_equal(snap.agents[v.vid]["online"], view["online"][v.vid])
    assert sum(st["updates"] > 0 for st in snap.agents.values()) > 30  # most agents have learned
    # a copy, not a view of the engine's arrays
    assert snap.server_load_cycles is not view["server_load"]


def test_engine_from_snapshot(phase2_snapshot) -> None:
    sc, snap, _ = phase2_snapshot
    e = Engine(sc, 99, initial=snap)
    try:
        np.testing.assert_array_equal(e.server_load, snap.server_load_cycles)
        np.testing.assert_array_equal(e.server_rate, snap.server_rate_hz)
        assert e.fleet.ids == [v.vid for v in snap.vehicles]
        np.testing.assert_array_equal(e.fleet.rate, [v.rate_hz for v in snap.vehicles])
        np.testing.assert_array_equal(e.fleet.load, [v.load_cycles for v in snap.vehicles])
        np.testing.assert_allclose(e.mobility.positions(e.fleet.ids), [[v.x, v.y] for v in snap.vehicles],
                                   atol=1e-9)
        assert len(e.agents) == len(snap.vehicles)
        for v in snap.vehicles:
            st = e.agents.export_state(v.vid)
            for part in ("online", "target", "adam_m", "adam_v"):
                np.testing.assert_array_equal(st[part], snap.agents[v.vid][part])
            assert st["temperature"] == snap.agents[v.vid]["temperature"]
            np.testing.assert_array_equal(st["replay"]["r"], snap.agents[v.vid]["replay"]["r"])
    finally:
        e.close()
    e2 = Engine(sc, 99, initial=snap, in_twin=True)
    try:
        assert all(e2.agents.temperature[e2.agents.slot(v.vid)] == sc.agent.temperature_start for v in snap.vehicles)
    finally:
        e2.close()


def test_clone_gives_only_mid_run_newcomers_a_peers_agent() -> None:
    def first_weights(mode: str) -> tuple[dict[str, np.ndarray], set[str]]:
        """Each vehicle's online weights when it is first seen, and the vehicles of the initial fleet."""
        data = grid_scenario(0.02, small_agent=True).model_dump()
        data["vehicles"]["newcomer_init"] = mode
        e = Engine(parse_scenario(data), 4)
        seen: dict[str, np.ndarray] = {}
        initial: set[str] = set()

        def look(engine: Engine) -> None:
            for vid in engine.fleet.ids:
                if vid not in seen:
                    seen[vid] = engine.agents.online[engine.agents.slot(vid)].numpy().copy()
            if engine.world.tick == 1:  # the initial fleet is placed on the first tick
                initial.update(engine.fleet.ids)

        e.before_tasks.append(look)
        try:
            e.run_until(e.sc.phases[1].start_s + 2.0)  # phase 1: 20 vehicles join
        finally:
            e.close()
        return seen, initial

    cold, initial = first_weights("cold")
    clone, initial_too = first_weights("clone")
    assert initial == initial_too and len({w.tobytes() for v, w in clone.items() if v in initial}) == len(initial)
    assert all(np.array_equal(cold[v], clone[v]) for v in initial)  # the initial fleet starts cold in both
    joined = set(clone) - initial
    assert len(joined) >= 15 and not any(np.array_equal(cold[v], clone[v]) for v in joined)  # newcomers: a peer's
