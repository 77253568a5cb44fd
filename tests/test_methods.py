"""Table I methods, checkpoints, the CLI, and one end-to-end experiment of all ten methods."""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch

from twinloop import cli
from twinloop.agent import AgentPool
from twinloop.checkpoint import FORMAT, load_agents, pack, save_agents, unpack
from twinloop.methods import TABLE_I, MethodSpec, parse_method, parse_methods, run_method
from twinloop.scenario import ScenarioError, load_scenario, parse_scenario

torch.set_num_threads(1)  # tiny matmuls; the machine is shared


# ---- method names and labels ---------------------------------------------------------------------------------


def test_table_i_names() -> None:
    assert TABLE_I == ["random", "online", "offline", "exploit-250", "exploit-500", "dt-k1", "dt-k2", "dt-k4",
                       "dt-multi-k1", "dt-multi-k2"]
    specs = parse_methods("all")
    assert [s.name for s in specs] == TABLE_I
    assert [s.label for s in specs] == [
        "Random", "Online", "Offline", "Exploit (T_DT=250)", "Exploit (T_DT=500)", "DT k=1 (T_DT=500)",
        "DT k=2 (T_DT=500)", "DT k=4 (T_DT=500)", "DT multi k=1 (T_DT=500)", "DT multi k=2 (T_DT=500)",
    ]
    assert len({s.label for s in specs}) == 10


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("random", MethodSpec("random", policy="random", learning=False)),
        ("online", MethodSpec("online")),
        ("offline", MethodSpec("offline", learning=False, offline=True)),
        ("exploit-250", MethodSpec("exploit-250", k=1, t_dt_s=250.0, exploit=True)),
        ("exploit-500", MethodSpec("exploit-500", k=1, t_dt_s=500.0, exploit=True)),
        ("dt-k1", MethodSpec("dt-k1", k=1)),
        ("dt-k2", MethodSpec("dt-k2", k=2)),
        ("dt-k4", MethodSpec("dt-k4", k=4)),
        ("dt-multi-k1", MethodSpec("dt-multi-k1", k=1, multi=True)),
        ("dt-multi-k2", MethodSpec("dt-multi-k2", k=2, multi=True)),
        ("dt-k2-250", MethodSpec("dt-k2-250", k=2, t_dt_s=250.0)),
        ("dt-multi-k4-100.5", MethodSpec("dt-multi-k4-100.5", k=4, t_dt_s=100.5, multi=True)),
        ("  Online ", MethodSpec("online")),
    ],
)
def test_parse_method(name: str, expected: MethodSpec) -> None:
    assert parse_method(name) == expected


@pytest.mark.parametrize(
    ("name", "label"),
    [("dt-k1", "DT k=1 (T_DT=500)"), ("exploit-250", "Exploit (T_DT=250)"), ("random", "Random"),
     ("online", "Online"), ("offline", "Offline"), ("dt-multi-k2", "DT multi k=2 (T_DT=500)"),
     ("dt-k2-250", "DT k=2 (T_DT=250)"), ("dt-multi-k4-100.5", "DT multi k=4 (T_DT=100.5)")],
)
def test_labels(name: str, label: str) -> None:
    assert parse_method(name).label == label


@pytest.mark.parametrize("bad", ["", "bogus", "dt", "dt-k", "dt-kx", "exploit", "exploit-", "dt-k1-", "online2",
                                 "random-1", "dt-single-k1"])
def test_unknown_method_raises(bad: str) -> None:
    with pytest.raises(ScenarioError, match="unknown method"):
        parse_method(bad)


def test_parse_methods_list() -> None:
    assert [s.name for s in parse_methods("online, dt-k1,random,")] == ["online", "dt-k1", "random"]
    assert [s.name for s in parse_methods(" ALL ")] == TABLE_I
    with pytest.raises(ScenarioError, match="twice"):
        parse_methods("online,dt-k1,online")
    with pytest.raises(ScenarioError, match="unknown method"):
        parse_methods("online,nope")


# ---- checkpoints ---------------------------------------------------------------------------------------------


def _assert_same(a, b) -> None:
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray)
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    else:
        assert type(a) is type(b) and a == b


def test_pack_unpack_round_trip_exact() -> None:
    rng = np.random.default_rng(0)
    obj = {
        "f32": rng.standard_normal(17).astype(np.float32),
        "f64": rng.standard_normal((3, 4)),
        "i64": np.arange(-5, 5, dtype=np.int64),
        "i32_3d": np.arange(24, dtype=np.int32).reshape(2, 3, 4),
        "u8": np.array([0, 255, 7], dtype=np.uint8),
        "bool": np.array([True, False, True]),
        "f16": np.array([1.5, -2.25], dtype=np.float16),
        "big_endian": np.arange(4, dtype=">f8"),
        "scalar_array": np.array(3.25),
        "empty": np.zeros((0, 5), dtype=np.float32),
        "non_contiguous": np.arange(20, dtype=np.float32).reshape(4, 5)[:, ::2],
        "special": np.array([np.inf, -np.inf, -0.0, 1e-310]),
        "nested": {"deeper": {"x": np.ones(2, dtype=np.float32), "n": 3, "s": "text", "none": None},
                   "list": [1, 2.5, "a", np.arange(3)]},
        "np_scalar": np.float32(0.5),
        7: "int key",
    }
    back = unpack(pack(obj))
    expected = {**obj, "np_scalar": 0.5}  # numpy scalars become plain Python numbers
    _assert_same(expected, back)
    assert np.isnan(unpack(pack(np.array([np.nan])))[0])
    assert back["f32"].flags.writeable  # a real array, not a read-only buffer view
    back["f32"][0] = 99.0


def test_pack_refuses_unknown_objects() -> None:
    with pytest.raises(TypeError):
        pack({"x": object()})


def test_save_load_agents_round_trip(tmp_path: Path) -> None:
    from twinloop.scenario import AgentConfig

    cfg = AgentConfig(hidden=16, head_hidden=8, buffer_size=40, batch_size=8, learning_starts=8)
    pool = AgentPool(cfg, 4, 3)
    rng = np.random.default_rng(0)
    for k in range(2):
        slot = pool.add(f"veh{k:04d}", k)
        for _ in range(20):
            s = rng.random(4).astype(np.float32)
            pool.store(slot, s, int(rng.integers(3)), -float(rng.random()), s)
        pool.learn(np.array([slot]))
    states = {vid: pool.export_state(vid) for vid in pool.slot_of}
    path = tmp_path / "sub" / "ckpt.msgpack"
    save_agents(path, states, {"seed": 3, "scenario": "x"})
    assert path.exists() and list(path.parent.iterdir()) == [path]  # no temp file left behind
    agents, meta = load_agents(path)
    assert meta == {"seed": 3, "scenario": "x"}
    _assert_same(states, agents)
    other = AgentPool(cfg, 4, 3)
    other.add("veh0001", 9, agents["veh0001"])  # loads as a valid agent state
    np.testing.assert_array_equal(other.online[0].numpy(), pool.online[pool.slot("veh0001")].numpy())


@pytest.mark.parametrize("kind", ["garbage", "truncated", "wrong_format", "not_a_map", "empty"])
def test_corrupt_checkpoint_raises(tmp_path: Path, kind: str) -> None:
    good = pack({"format": FORMAT, "meta": {}, "agents": {"v": {"w": np.ones(8, np.float32)}}})
    blob = {
        "garbage": b"\xc1\xc1 definitely not msgpack",
        "truncated": good[: len(good) // 2],
        "wrong_format": pack({"format": "something-else/9", "meta": {}, "agents": {}}),
        "not_a_map": pack([1, 2, 3]),
        "empty": b"",
    }[kind]
    path = tmp_path / "bad.msgpack"
    path.write_bytes(blob)
    with pytest.raises(ValueError):
        load_agents(path)


# ---- run_method on the grid-walk stand-in -------------------------------------------------------------------


def _grid_scenario(scale: float):
    data = load_scenario("reference").scaled(scale).model_dump()
    data["mobility"]["backend"] = "grid-walk"
    data["agent"].update(hidden=32, head_hidden=16, buffer_size=64, batch_size=4, learning_starts=4)
    return parse_scenario(data)


def test_online_checkpoint_then_offline(tmp_path: Path) -> None:
    sc = _grid_scenario(0.02)  # 70 simulated seconds, up to 65 vehicles
    with pytest.raises(ScenarioError, match="checkpoint"):
        run_method(sc, parse_method("offline"), 1)
    online = run_method(sc, parse_method("online"), 1, checkpoint_dir=tmp_path)
    assert online.events == [] and online.twin == [] and online.wall_s > 0
    agents, meta = load_agents(tmp_path / "online-seed1.msgpack")
    assert meta["seed"] == 1 and meta["time_s"] == pytest.approx(sc.duration_s)
    assert set(agents) == {f"veh{i:04d}" for i in range(65)}  # every vehicle ever, also those that left
    assert max(st["updates"] for st in agents.values()) > 0

    offline = run_method(sc, parse_method("offline"), 1, checkpoint_dir=tmp_path)
    assert len(offline.records) == len(online.records)  # same tasks (vehicle streams do not depend on actions)
    assert [(r.sim_time, r.vehicle, r.demand_cycles) for r in offline.records] == \
        [(r.sim_time, r.vehicle, r.demand_cycles) for r in online.records]
    assert [r.action for r in offline.records] != [r.action for r in online.records]
    again = run_method(sc, parse_method("offline"), 1, checkpoint_dir=tmp_path)
    assert [r.action for r in again.records] == [r.action for r in offline.records]


# ---- the command line -------------------------------------------------------------------------------------


def test_cli_scenario_commands(capsys) -> None:
    assert cli.main(["scenario"]) == 0
    assert capsys.readouterr().out.split() == ["paper", "reference"]
    assert cli.main(["scenario", "paper"]) == 0
    assert "paper: valid (4 phases, 16 servers, 3500 s)" in capsys.readouterr().out
    assert cli.main(["scenario", "reference", "--show"]) == 0
    assert json.loads(capsys.readouterr().out)["name"] == "reference"
    assert cli.main(["scenario", "nope_nothing"]) == 2
    assert "shipped ones" in capsys.readouterr().err


def test_cli_experiment_argument_errors(tmp_path: Path, capsys) -> None:
    out = tmp_path / "o"
    assert cli.main(["experiment", "--methods", "bogus", "--out", str(out), "--no-progress"]) == 2
    assert "unknown method" in capsys.readouterr().err
    assert cli.main(["experiment", "--time-scale", "2", "--out", str(out), "--no-progress"]) == 2
    assert "time scale" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit):
        cli.main(["experiment", "--seeds", "0", "--out", str(out)])


# ---- end to end --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_experiment_all_methods_end_to_end(tmp_path: Path) -> None:
    rc = cli.main(["experiment", "--scenario", "reference", "--methods", "all", "--time-scale", "0.05",
                   "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    sc = load_scenario("reference").scaled(0.05)

    # tasks.csv
    with (tmp_path / "tasks.csv").open() as fh:
        reader = csv.DictReader(fh)
        assert {"method", "seed", "sim_time", "vehicle", "task_id", "action", "latency_s", "phase"} <= set(
            reader.fieldnames)
        rows = list(reader)
    by_method: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_method[r["method"]].append(r)
    assert set(by_method) == set(TABLE_I)
    for m, rs in by_method.items():
        assert len(rs) > 500, m
        assert {r["seed"] for r in rs} == {"1"}
        assert {int(r["phase"]) for r in rs} == {0, 1, 2, 3}, m
        for r in rs:
            assert int(r["phase"]) == sc.phase_index(float(r["sim_time"]))
            assert 0 <= int(r["action"]) < sc.n_actions
            assert float(r["latency_s"]) > 0
    # the same tasks for every method: the vehicles' streams do not depend on the decisions
    tasks_of = {m: [(r["sim_time"], r["vehicle"], r["demand_cycles"], r["data_bits"]) for r in rs]
                for m, rs in by_method.items()}
    assert all(t == tasks_of["random"] for t in tasks_of.values())
    # learning D3QN methods take identical decisions until a twin first changes an agent (first sync >= 27 s)
    early = {m: [r["action"] for r in by_method[m] if float(r["sim_time"]) < 26.9]
             for m in ("online", "dt-k1", "dt-k2", "dt-k4", "dt-multi-k1", "dt-multi-k2", "exploit-250",
                       "exploit-500")}
    assert len(early["online"]) > 50
    assert all(a == early["online"] for a in early.values())
    # random: local with probability 1/21, otherwise uniform over the 16 servers
    acts = np.array([int(r["action"]) for r in by_method["random"]])
    assert 0.015 < (acts == 0).mean() < 0.09
    assert len(np.unique(acts)) == 17

    # table.md: one line per method
    table = (tmp_path / "table.md").read_text()
    ours = table.split("## Paper Table I")[0]
    for spec in parse_methods("all"):
        assert sum(line.startswith(f"| {spec.label} |") for line in ours.splitlines()) == 1, spec.label

    for png in ("phase_means.png", "trajectory.png"):
        data = (tmp_path / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000

    # run.json
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["seeds"] == [1]
    assert meta["time_scale"] == 0.05
    assert {"numpy", "torch", "libsumo", "python", "twinloop"} <= set(meta["versions"])
    assert meta["versions"]["numpy"] == np.__version__
    resolved = parse_scenario(meta["resolved_scenario"])
    assert resolved == sc
    runs = {r["method"]: r for r in meta["runs"]}
    assert set(runs) == set(TABLE_I)
    for m, r in runs.items():
        assert r["seed"] == 1 and r["wall_s"] > 0
        assert r["tasks"] == len(by_method[m])
    for m in ("random", "online", "offline"):
        assert runs[m]["events"] == [] and runs[m]["twin"] == []
    for spec in parse_methods("all"):
        if spec.k is None:
            continue
        events = runs[spec.name]["events"]
        kinds = [e["kind"] for e in events]
        assert set(kinds) <= {"trigger", "sync", "skipped"}
        assert "trigger" in kinds and "sync" in kinds, spec.name
        triggers = [e for e in events if e["kind"] in ("trigger", "skipped")]
        assert len(triggers) == len(sc.trigger_times(spec.k))
        for e, tt in zip(triggers, sc.trigger_times(spec.k), strict=True):
            assert tt - 1e-9 <= e["time_s"] < tt + sc.step_s  # on the first tick at or after the trigger time
        t_dt = spec.t_dt_s * 0.05 if spec.t_dt_s is not None else sc.twin.t_dt_s
        n_scen = len(sc.twin.multi_scenarios) if spec.multi else 1
        delay = n_scen * t_dt / sc.twin.speedup
        pending = None
        for e in events:
            if e["kind"] == "trigger":
                assert pending is None
                assert e["vehicles"] > 0
                pending = e["time_s"]
            elif e["kind"] == "sync":
                assert pending is not None
                assert e["time_s"] - pending == pytest.approx(delay, abs=sc.step_s)
                assert e["agents"] > 0
                pending = None
        n_sync = kinds.count("sync")
        assert len(runs[spec.name]["twin"]) == n_sync
        for tw in runs[spec.name]["twin"]:
            assert tw["sim_s"] == pytest.approx(n_scen * t_dt)
            assert len(tw["scenarios"]) == n_scen

    # the twin helps: the multi-scenario twin (k=2) ends far below Random and Online in phase 3
    def mean(m: str, phase: int) -> float:
        return float(np.mean([float(r["latency_s"]) for r in by_method[m] if int(r["phase"]) == phase]))

    assert mean("dt-multi-k2", 3) < 0.5 * mean("random", 3)
    assert mean("dt-multi-k2", 3) < 0.5 * mean("online", 3)
    assert mean("random", 2) > mean("random", 0)  # the degraded servers show
    assert (tmp_path / "checkpoints" / "online-seed1.msgpack").exists()


def test_pack_object_array_refused_or_round_trips() -> None:
    arr = np.array([1, "a"], dtype=object)
    try:
        blob = pack({"o": arr})
    except TypeError:
        return  # refusing to encode is fine
    assert list(unpack(blob)["o"]) == [1, "a"]
