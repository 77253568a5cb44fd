"""src/twinloop/env.py: the PettingZoo environment on the engines' world and tick; its CleanRL example."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import grid_scenario
from pettingzoo.test import parallel_api_test

from twinloop import observation
from twinloop.engine import Engine
from twinloop.env import ActionError, TwinLoopEnv
from twinloop.scenario import Scenario

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "cleanrl_dqn.py"
D3QN_EXAMPLE = EXAMPLE.with_name("cleanrl_d3qn.py")


def small() -> Scenario:
    """70 simulated s (140 ticks) of the reference's phases on the grid walk: 45 vehicles, then 65, 60, 55."""
    return grid_scenario(0.02)


def episode(env: TwinLoopEnv, seed: int, rng: np.random.Generator) -> list[tuple]:
    """Every step's (observations, rewards, terminations, truncations) under random actions for the tasks."""
    obs, infos = env.reset(seed=seed)
    out = [(obs, {}, {}, {})]
    n = env.action_space(env.possible_agents[0]).n
    while env.agents:
        actions = {vid: int(rng.integers(n)) for vid in env.agents if infos[vid]["has_task"]}
        obs, rewards, terminations, truncations, infos = env.step(actions)
        out.append((obs, rewards, terminations, truncations))
    return out


def same(a: list[tuple], b: list[tuple]) -> bool:
    def flat(steps: list[tuple]) -> list:
        items = [item for step in steps for d in step for item in d.items()]
        return [(k, v.tobytes() if isinstance(v, np.ndarray) else v) for k, v in items]

    return flat(a) == flat(b)


def test_the_parallel_api_test_passes_with_vehicles_joining_and_leaving() -> None:
    env = TwinLoopEnv(small())
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # pettingzoo's "live agent was not given ..." fail too
        parallel_api_test(env, num_cycles=1000)
    steps = episode(env, 4, np.random.default_rng(0))
    env.close()
    first = set(steps[0][0])
    ended = {vid for _, _, term, _ in steps for vid, done in term.items() if done}
    joined = {vid for obs, *_ in steps for vid in obs} - first
    assert len(first) == 45 and len(joined) == 20 and len(ended) == 10  # 45 -> 65 -> 60 -> 55
    assert all(not obs[vid].any() for obs, _, term, _ in steps for vid, done in term.items() if done)
    last_obs, _, last_term, last_trunc = steps[-1]
    assert set(last_trunc) == set(last_obs) and all(last_trunc.values()) and not any(last_term.values())
    assert len(steps) - 1 == 140 and max(r.sim_time for r in env.records) == 70.0  # Engine.run_until's ticks
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_a_seed_gives_the_same_episode_and_another_seed_another() -> None:
    env = TwinLoopEnv(small())
    a = episode(env, 5, np.random.default_rng(1))
    b = episode(env, 5, np.random.default_rng(1))
    other = episode(env, 6, np.random.default_rng(1))
    env.reset(seed=4)
    after_4 = env.reset()  # no seed: the one after the last episode's
    env.close()
    assert same(a, b) and not same(a, other)
    assert same([(after_4[0], {}, {}, {})], [a[0]])
    rewards = [r for _, rw, _, _ in a for r in rw.values() if r != 0.0]
    assert len(rewards) > 300 and all(r < 0 for r in rewards)


def test_fed_an_engine_runs_actions_the_env_gives_its_observations_and_latencies_exactly(monkeypatch) -> None:
    sc, seed = small(), 9
    seen: list[np.ndarray] = []  # what the engine's agents observed, one array per tick with tasks
    build = observation.build_states

    def recorded(*args, **kwargs) -> np.ndarray:
        seen.append(build(*args, **kwargs))
        return seen[-1]

    monkeypatch.setattr(observation, "build_states", recorded)
    engine = Engine(sc, seed, policy="random")
    engine.run_until(sc.duration_s)
    engine.close()
    monkeypatch.undo()
    taken = {(r.sim_time, r.vehicle): r.action for r in engine.records}

    env = TwinLoopEnv(sc)
    obs, infos = env.reset(seed=seed)
    shown, latencies = [], []
    while env.agents:
        deciding = [vid for vid in env.agents if infos[vid]["has_task"]]
        if deciding:
            shown.append(np.stack([obs[vid] for vid in deciding]))
        obs, rewards, _, _, infos = env.step({vid: taken[(env.world.t, vid)] for vid in deciding})
        latencies += [-rewards[vid] for vid in deciding]
    env.close()
    assert len(engine.records) > 300 and len({r.action for r in engine.records}) > 10
    assert env.records == engine.records  # every field of every task, floats exactly
    assert latencies == [r.latency_s for r in engine.records]
    assert len(shown) == len(seen) and all(np.array_equal(a, b) for a, b in zip(shown, seen, strict=True))


def test_a_bad_action_is_refused_before_anything_changes() -> None:
    sc = small()
    env, twin = TwinLoopEnv(sc), TwinLoopEnv(sc)  # two grid-walk worlds side by side; twin sees no bad input
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    obs, infos = env.reset(seed=2)
    twin.reset(seed=2)
    while not any(i["has_task"] for i in infos.values()):
        obs, _, _, _, infos = env.step({})
        twin.step({})
    due = [vid for vid in env.agents if infos[vid]["has_task"]]
    idle = next(vid for vid in env.agents if not infos[vid]["has_task"])
    good = dict.fromkeys(due, 1)
    state = (env.world.tick, env.world.fleet.load.copy(), env.world.server_load.copy(), len(env.records))
    bad = [
        ({**good, due[0]: sc.n_actions}, r"not in Discrete\(17\)"),
        ({**good, due[0]: -1}, "not in Discrete"),
        ({**good, idle: 1.0}, "not in Discrete"),  # checked even where it would be ignored
        ({**good, "veh9999": 0}, "not agents now"),
        ({vid: 0 for vid in due[1:]}, "no action"),
    ]
    for actions, message in bad:
        with pytest.raises(ActionError, match=message):
            env.step(actions)
    after = (env.world.tick, env.world.fleet.load, env.world.server_load, len(env.records))
    assert state[0] == after[0] and state[3] == after[3]
    assert np.array_equal(state[1], after[1]) and np.array_equal(state[2], after[2])
    mine, theirs = env.step({**good, idle: 3}), twin.step(good)  # an idle vehicle's action is ignored
    env.close()
    twin.close()
    assert same([mine[:4]], [theirs[:4]]) and env.records == twin.records and len(env.records) == len(due)


def test_the_cleanrl_example_trains_over_the_env_and_prints_the_phase_means(tmp_path: Path) -> None:
    scenario = tmp_path / "grid.yaml"
    scenario.write_text(yaml.safe_dump(grid_scenario(small_agent=True).model_dump(mode="json")))
    flags = ["--scenario", str(scenario), "--time-scale", "0.02", "--seed", "3", "--learning-starts", "64"]
    out = subprocess.run([sys.executable, str(EXAMPLE), *flags], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    means = dict(re.findall(r"^(\w+) +mean +(\d+\.\d+) s", out.stdout, re.M))
    assert set(means) == {"warmup", "phase1", "phase2", "phase3"}, out.stdout


def test_the_cleanrl_d3qn_example_runs_seeds_in_turn_and_prints_each_phase_mean(tmp_path: Path) -> None:
    scenario = tmp_path / "grid.yaml"  # the small agent learns within the 70 s: from its 4th task on
    scenario.write_text(yaml.safe_dump(grid_scenario(small_agent=True).model_dump(mode="json")))
    flags = ["--scenario", str(scenario), "--time-scale", "0.02", "--seeds", "3-4", "--out", "m.csv"]
    out = subprocess.run([sys.executable, str(D3QN_EXAMPLE), *flags], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    phases = ["warmup", "phase1", "phase2", "phase3"]
    per_seed = re.findall(r"^(\w+) +mean +(\d+\.\d+) s  \(n (\d+)\)$", out.stdout, re.M)
    assert [name for name, _, _ in per_seed] == phases * 2, out.stdout
    assert all(int(n) > 0 for *_, n in per_seed), out.stdout
    over_seeds = dict(re.findall(r"^(\w+) +mean +\d+\.\d+ ± (\d+\.\d+) s$", out.stdout, re.M))
    assert list(over_seeds) == phases, out.stdout
    rows = (tmp_path / "m.csv").read_text().splitlines()
    assert rows[0] == "seed,phase,mean_latency_s,tasks" and len(rows) == 9
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.yaml", "m.csv"]  # nothing else written
