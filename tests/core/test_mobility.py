"""Mobility backends: network generation and reading, RSU placement, SUMO behaviour (real libsumo) and the
grid-walk stand-in."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from helpers import _trace

from twinloop import mobility
from twinloop.mobility import (
    GridWalkMobility,
    NetworkError,
    SumoMobility,
    lattice_positions,
    make_mobility,
    network_info,
    network_path,
    spread_junctions,
)
from twinloop.scenario import MobilityConfig, NetworkConfig, load_scenario

CFG = MobilityConfig()
SPIDER = NetworkConfig(type="spider", spider={"arms": 8, "circles": 5, "space_m": 200.0, "omit_center": True})
RANDOM = NetworkConfig(type="random", random={"iterations": 60, "seed": 4})
ONE_WAY = NetworkConfig(type="random", random={"iterations": 120, "seed": 2, "bidi_probability": 0.5})
GENERATED = {"spider": SPIDER, "random": RANDOM, "one-way": ONE_WAY}


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("netcache")
    network_path(CFG.network, path)
    return path


@pytest.fixture
def sim(cache_dir: Path):
    m = SumoMobility(CFG, step_s=0.5, seed=3, cache_dir=cache_dir)
    m.start()
    yield m
    m.close()


# ---- network --------------------------------------------------------------------------------------------


def test_network_cached_and_byte_identical(tmp_path: Path) -> None:
    p1 = network_path(CFG.network, tmp_path)
    first = p1.read_bytes()
    mtime = p1.stat().st_mtime_ns
    p2 = network_path(CFG.network, tmp_path)
    assert p1 == p2 and p2.stat().st_mtime_ns == mtime  # cached, not regenerated
    p1.unlink()
    assert network_path(CFG.network, tmp_path).read_bytes() == first  # regeneration is byte-identical
    assert b"generated on" not in first
    assert list(tmp_path.iterdir()) == [p1]  # no temp files left behind
    other = network_path(NetworkConfig(grid_number=3), tmp_path)
    assert other != p1 and "sumo1.28.0" in other.name


def test_network_concurrent_generation(tmp_path: Path) -> None:
    code = "import sys; from twinloop.mobility import network_path; from twinloop.scenario import NetworkConfig; "
    code += "print(network_path(NetworkConfig(), sys.argv[1]))"
    procs = [
        subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE)
        for _ in range(4)
    ]
    paths = {p.communicate(timeout=60)[0].decode().strip() for p in procs}
    assert all(p.returncode == 0 for p in procs) and len(paths) == 1
    assert [str(f) for f in tmp_path.iterdir()] == list(paths)  # one complete file, no temp files left
    assert Path(paths.pop()).read_bytes() == network_path(CFG.network, tmp_path).read_bytes()


def test_network_shape(cache_dir: Path) -> None:
    root = ET.parse(network_path(CFG.network, cache_dir)).getroot()
    junctions = [j for j in root.iter("junction") if j.get("type") != "internal"]
    assert len(junctions) == 121
    xs = sorted({float(j.get("x")) for j in junctions})
    assert len(xs) == 11 and xs[0] == 0.0 and xs[-1] == 2000.0
    assert [float(v) for v in root.find("location").get("convBoundary").split(",")] == [0, 0, 2000, 2000]
    edges = [e for e in root.iter("edge") if e.get("function") != "internal"]
    assert len(edges) == 440 and all(len(e.findall("lane")) == 3 for e in edges)
    assert any(j.get("type") == "traffic_light" for j in junctions)


def test_netgenerate_failure_raises(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = tmp_path / "sumo"
    (fake / "bin").mkdir(parents=True)
    script = fake / "bin" / "netgenerate"
    script.write_text("#!/bin/sh\necho 'boom: bad option' >&2\nexit 3\n")
    script.chmod(0o755)
    monkeypatch.setattr(mobility, "sumo_home", lambda: fake)
    with pytest.raises(RuntimeError, match="boom: bad option"):
        network_path(CFG.network, tmp_path / "cache")
    assert list((tmp_path / "cache").iterdir()) == []


def test_grid_network_info(cache_dir: Path) -> None:
    info = network_info(network_path(CFG.network, cache_dir))
    assert info.bounds == (0.0, 0.0, 2000.0, 2000.0)
    assert len(info.edges) == 440 and len(info.lanes) == 3 * 440 and len(info.junctions) == 121
    assert list(info.edges) == sorted(info.edges)  # what routes drew from before: every edge, sorted


@pytest.fixture(scope="module")
def nets(tmp_path_factory: pytest.TempPathFactory, cache_dir: Path) -> dict[str, Path]:
    """The spider, random and one-way random networks, and a copy of the spider as a user's file."""
    out = {name: network_path(cfg, cache_dir) for name, cfg in GENERATED.items()}
    out["file"] = tmp_path_factory.mktemp("user") / "city.net.xml"
    shutil.copy(out["spider"], out["file"])
    return out


def test_spider_and_random_networks(nets: dict[str, Path], cache_dir: Path, tmp_path: Path) -> None:
    spider = network_info(nets["spider"])
    assert spider.bounds == (0.0, 0.0, 2000.0, 2000.0)  # 5 rings 200 m apart around the centre
    assert len(spider.junctions) == 8 * 5  # arms x rings, no centre
    assert nets["spider"].name.startswith("spider-") and nets["random"].name.startswith("random-")
    random = network_info(nets["random"])
    assert len(random.edges) >= 40 and random.bounds[2] > 500
    # netgenerate's seed is the scenario's: the same network again, another one for another seed
    assert network_path(RANDOM, tmp_path).read_bytes() == nets["random"].read_bytes()
    other = network_path(NetworkConfig(type="random", random={"iterations": 60, "seed": 5}), cache_dir)
    assert other.read_bytes() != nets["random"].read_bytes()


def test_drivable_edges_leave_out_what_leads_nowhere(nets: dict[str, Path]) -> None:
    root = ET.parse(nets["one-way"]).getroot()
    every = {e.get("id") for e in root.iter("edge") if e.get("function") != "internal"}
    info = network_info(nets["one-way"])
    assert 2 <= len(info.edges) < len(every) and set(info.edges) < every
    assert {lane.rsplit("_", 1)[0] for lane in info.lanes} == set(info.edges)


def _rewrite(src: Path, dest: Path, change) -> Path:
    dest.write_text(change(src.read_text()))
    return dest


def test_unusable_networks_raise(nets: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(NetworkError, match="no network file"):
        network_path(NetworkConfig(type="file", file=tmp_path / "missing.net.xml"))
    no_cars = _rewrite(nets["spider"], tmp_path / "walk.net.xml",
                       lambda t: re.sub(r"<lane ", '<lane allow="pedestrian" ', t))  # fmt: skip
    with pytest.raises(NetworkError, match="no roads a passenger car can drive on"):
        network_info(no_cars)
    with pytest.raises(NetworkError, match="not a SUMO network"):
        network_info(_rewrite(nets["spider"], tmp_path / "x.net.xml", lambda _: "<routes/>"))
    with pytest.raises(NetworkError, match="not XML"):
        network_info(_rewrite(nets["spider"], tmp_path / "y.net.xml", lambda t: t[: len(t) // 2]))


def test_lattice_rule_is_the_shipped_grid_placement() -> None:
    expected = [(s.x, s.y) for s in load_scenario("reference").servers]
    assert lattice_positions((0.0, 0.0, 2000.0, 2000.0), 4, 4) == expected
    row = lattice_positions((100.0, 0.0, 400.0, 100.0), 1, 3)
    assert row == [(150.0, 50.0), (250.0, 50.0), (350.0, 50.0)]


def test_junction_rule_spreads_deterministically(nets: dict[str, Path], tmp_path: Path) -> None:
    info = network_info(nets["random"])
    picks = spread_junctions(info, 6)
    junctions = {(x, y) for _, x, y in info.junctions}
    assert len(set(picks)) == 6 and set(picks) <= junctions
    centre = np.array([(info.bounds[0] + info.bounds[2]) / 2, (info.bounds[1] + info.bounds[3]) / 2])
    assert np.linalg.norm(picks[0] - centre) == min(np.linalg.norm(np.array(j) - centre) for j in junctions)
    # each pick is the junction farthest from the picks before it
    for k in range(1, 6):
        gap = {j: min(np.hypot(j[0] - p[0], j[1] - p[1]) for p in picks[:k]) for j in junctions}
        assert gap[picks[k]] == max(gap.values())
    assert spread_junctions(network_info(network_path(RANDOM, tmp_path)), 6) == picks  # regenerated: the same
    with pytest.raises(NetworkError, match="junctions"):
        spread_junctions(info, len(info.junctions) + 1)


# ---- SUMO -----------------------------------------------------------------------------------------------


def test_time_and_random_vehicles(sim: SumoMobility) -> None:
    assert sim.time == 0.0
    ids = [f"v{i}" for i in range(20)]
    for vid in ids:
        sim.add_vehicle(vid, speed=10.0)
    assert sim.pending() == set(ids) and sim.on_road() == set()
    assert np.isnan(sim.positions(ids)).all()
    assert sim.step() == 0.5 and sim.step() == 1.0
    assert sim.on_road() | sim.pending() == set(ids)
    p = sim.positions(ids)
    assert p.shape == (20, 2) and p.dtype == np.float64
    present = ~np.isnan(p[:, 0])
    assert present.sum() >= 15 and (p[present] > -20).all() and (p[present] < 2020).all()


def test_fast_inserts_are_not_dropped(sim: SumoMobility) -> None:
    # departing at full speed just before a red light, or on a lane that does not lead on, makes SUMO drop
    # the vehicle for good; the speed cap and lane choice must get every vehicle onto the road
    rng = np.random.default_rng(0)
    ids = [f"v{i}" for i in range(65)]
    for i, vid in enumerate(ids):
        sim.add_vehicle(vid, position=tuple(rng.uniform(0, 2000, 2)) if i % 2 else None, speed=13.0)
    for _ in range(10):
        sim.step()
    assert sim.on_road() == set(ids) and sim.pending() == set()


def test_vehicle_dropped_by_sumo_is_added_again(sim: SumoMobility) -> None:
    import libsumo

    sim.add_vehicle("a", position=(1000.0, 1100.0))
    libsumo.vehicle.remove("a")  # behind our back, as SUMO does with a vehicle it cannot insert
    sim.step()
    sim.step()
    assert sim.on_road() == {"a"}
    assert np.linalg.norm(sim.positions(["a"])[0] - (1000.0, 1100.0)) < 30.0


def test_velocity_matches_displacement(sim: SumoMobility) -> None:
    ids = [f"v{i}" for i in range(30)]
    for vid in ids:
        sim.add_vehicle(vid, speed=13.0)
    for _ in range(100):
        sim.step()
    p0 = sim.positions(ids)
    sim.step()
    p1, v = sim.positions(ids), sim.velocities(ids)
    disp = (p1 - p0) / 0.5
    moving = np.linalg.norm(v, axis=1) > 1.0
    assert moving.sum() >= 10
    d, v = disp[moving], v[moving]
    cos = (d * v).sum(1) / np.linalg.norm(d, axis=1) / np.linalg.norm(v, axis=1)
    assert np.median(cos) > 0.95


@pytest.mark.parametrize(
    "xy", [(1000.0, 1100.0), (100.0, 3.0), (1000.0, 1000.0), (1503.0, 396.0), (0.0, 0.0)]
)
def test_add_at_position(sim: SumoMobility, xy: tuple[float, float]) -> None:
    sim.add_vehicle("a", position=xy, speed=8.0)
    for _ in range(3):
        sim.step()
        if "a" in sim.on_road():
            break
    assert "a" in sim.on_road()
    assert np.linalg.norm(sim.positions(["a"])[0] - xy) < 30.0
    assert sim.velocities(["a"])[0] @ sim.velocities(["a"])[0] <= 13.0**2 + 1e-6


def test_vehicles_never_leave(cache_dir: Path) -> None:
    # one way-point makes routes short, so they run out (and get extended) many times in 2000 steps
    cfg = MobilityConfig(route_waypoints=1)
    with SumoMobility(cfg, step_s=0.5, seed=1, cache_dir=cache_dir) as m:
        ids = [f"v{i}" for i in range(8)]
        for vid in ids:
            m.add_vehicle(vid, speed=13.0)
        m.set_speed_factor(2.0)  # faster: more edges covered
        start = None
        travelled = np.zeros(len(ids))
        for k in range(2000):
            m.step()
            assert m.on_road() | m.pending() == set(ids), f"lost a vehicle at step {k}"
            p = m.positions(ids)
            if start is not None:
                travelled += np.nan_to_num(np.linalg.norm(p - start, axis=1))
            start = p
        assert m.on_road() == set(ids)
        assert (travelled > 3000).all()  # well past a one-way-point route (a few hundred metres)


def test_remove_on_road_and_pending(sim: SumoMobility) -> None:
    sim.add_vehicle("waiting")
    assert "waiting" in sim.pending()
    sim.remove_vehicle("waiting")  # before its first step
    # five vehicles on the same spot of a three-lane road: some cannot be inserted and keep waiting
    ids = list("abcde")
    for vid in ids:
        sim.add_vehicle(vid, position=(1000.0, 1100.0))
    sim.step()
    waiting, driving = sim.pending(), sim.on_road()
    assert waiting and driving and waiting | driving == set(ids) and not waiting & driving
    sim.remove_vehicle(min(waiting))
    sim.remove_vehicle(min(driving))
    left = set(ids) - {min(waiting), min(driving)}
    assert sim.on_road() | sim.pending() == left
    for vid in left:
        sim.remove_vehicle(vid)
    assert sim.on_road() == set() and sim.pending() == set()
    for _ in range(3):
        sim.step()
    assert sim.on_road() == set() and sim.pending() == set()
    with pytest.raises(KeyError):
        sim.remove_vehicle("a")
    sim.add_vehicle("a")  # the id can be reused
    sim.step()
    assert sim.on_road() == {"a"}


def test_speed_factor(sim: SumoMobility) -> None:
    import libsumo

    ids = [f"v{i}" for i in range(20)]
    for vid in ids:
        sim.add_vehicle(vid, speed=13.0)

    def mean_speed(steps: int) -> float:
        speeds = []
        for _ in range(steps):
            sim.step()
            speeds.append(np.nanmean(np.linalg.norm(sim.velocities(ids), axis=1)))
        return float(np.mean(speeds))

    fast = mean_speed(200)
    sim.set_speed_factor(0.4)
    mean_speed(20)  # let them brake
    slow = mean_speed(200)
    assert slow < 0.6 * fast
    sim.add_vehicle("late")
    assert libsumo.vehicle.getSpeedFactor("late") == pytest.approx(0.4)


def test_second_simulation_guard(cache_dir: Path) -> None:
    m1 = SumoMobility(CFG, step_s=0.5, seed=0, cache_dir=cache_dir)
    m2 = SumoMobility(CFG, step_s=0.5, seed=0, cache_dir=cache_dir)  # not started yet: allowed
    m1.start()
    try:
        with pytest.raises(RuntimeError, match="one simulation per process"):
            SumoMobility(CFG, step_s=0.5, seed=1, cache_dir=cache_dir)
        with pytest.raises(RuntimeError, match="one simulation per process"):
            m2.start()
    finally:
        m1.close()
    m2.start()  # start after close works
    m2.add_vehicle("x")
    m2.step()
    assert m2.on_road() == {"x"}
    m2.close()
    m2.close()  # idempotent


def test_restart_same_object_repeats(cache_dir: Path) -> None:
    m = SumoMobility(CFG, step_s=0.5, seed=5, cache_dir=cache_dir)
    m.start()
    a = _trace(m)
    m.close()
    m.start()
    b = _trace(m)
    m.close()
    np.testing.assert_array_equal(a, b)


_RUN = textwrap.dedent(
    """
    import sys
    import numpy as np
    from pathlib import Path
    sys.path.insert(0, sys.argv[4])
    from helpers import _trace
    from twinloop.mobility import SumoMobility
    from twinloop.scenario import MobilityConfig
    seed, cache, out = int(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
    with SumoMobility(MobilityConfig(), step_s=0.5, seed=seed, cache_dir=cache) as m:
        np.save(out, _trace(m))
    """
)


def test_deterministic_across_processes(cache_dir: Path, tmp_path: Path) -> None:
    here = Path(__file__).resolve().parent.parent  # tests/, where helpers.py is
    runs = {name: (seed, tmp_path / f"{name}.npy") for name, seed in [("a", 7), ("b", 7), ("c", 8)]}
    procs = [
        subprocess.Popen([sys.executable, "-c", _RUN, str(seed), str(cache_dir), str(out), str(here)])
        for seed, out in runs.values()
    ]
    assert [p.wait(timeout=60) for p in procs] == [0, 0, 0]
    a, b, c = (np.load(out) for _, out in runs.values())
    assert a.shape == (300, 12, 2) and np.isfinite(a[-1]).sum() >= 2 * 9
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(np.nan_to_num(a), np.nan_to_num(c))


# one-way: most points of its box are nearest a lane that leads nowhere (cut off by one-way roads)
@pytest.mark.parametrize("name", ["spider", "random", "file", "one-way"])
def test_vehicles_drive_on_other_networks(nets: dict[str, Path], cache_dir: Path, name: str) -> None:
    cfg = NetworkConfig(type="file", file=nets["file"]) if name == "file" else GENERATED[name]
    info = network_info(nets[name])
    x0, y0, x1, y1 = info.bounds
    rng = np.random.default_rng(0)
    ids = [f"v{i}" for i in range(30)]
    with SumoMobility(MobilityConfig(network=cfg), step_s=0.5, seed=2, cache_dir=cache_dir) as m:
        assert m.net_file == nets[name]
        for i, vid in enumerate(ids):  # every other one at a point of the box: the nearest drivable lane
            m.add_vehicle(
                vid, position=(rng.uniform(x0, x1), rng.uniform(y0, y1)) if i % 2 else None, speed=8.0
            )
        for _ in range(200):
            m.step()
        assert m.on_road() == set(ids)
        roads = {m.ls.vehicle.getRoadID(vid) for vid in ids}
        assert all(r in info.edges or r.startswith(":") for r in roads)  # drivable edges or their junctions
        p = m.positions(ids)
        assert (p >= (x0 - 20, y0 - 20)).all() and (p <= (x1 + 20, y1 + 20)).all()


# ---- grid walk ------------------------------------------------------------------------------------------


def _grid_trace(seed: int) -> np.ndarray:
    m = GridWalkMobility(MobilityConfig(backend="grid-walk"), step_s=0.5, seed=seed)
    ids = [f"v{i}" for i in range(20)]
    for i, vid in enumerate(ids):
        m.add_vehicle(vid, position=(97.0 * i, 1999.0 - 80.0 * i) if i % 2 else None)
    m.set_speed_factor(3.0)
    out = []
    for _ in range(2000):
        m.step()
        out.append(m.positions(ids))
    return np.stack(out)


def test_grid_walk_stays_on_grid_and_is_deterministic() -> None:
    a = _grid_trace(0)
    assert np.isfinite(a).all()
    assert (a >= -1e-6).all() and (a <= 2000 + 1e-6).all()
    on_line = np.isclose(np.mod(a + 1e-6, 200.0), 0.0, atol=1e-3).any(axis=2)
    assert on_line.all()  # one coordinate always on a grid line
    np.testing.assert_array_equal(a, _grid_trace(0))
    assert not np.array_equal(a, _grid_trace(1))
    assert np.abs(a[-1] - a[0]).sum() > 0


def test_grid_walk_api() -> None:
    m = make_mobility(MobilityConfig(backend="grid-walk"), step_s=1.0, seed=0)
    assert isinstance(m, GridWalkMobility)
    m.start()
    m.add_vehicle("a", position=(410.0, 1003.0))
    np.testing.assert_allclose(m.positions(["a"])[0], (410.0, 1000.0))  # snapped to the nearest grid line
    m.add_vehicle("b")
    assert m.on_road() == {"a", "b"} and m.pending() == set()
    assert m.step() == 1.0 and m.time == 1.0
    assert np.linalg.norm(m.velocities(["a"])[0]) == pytest.approx(13.0)
    m.set_speed_factor(0.5)
    p0 = m.positions(["a"])[0]
    m.step()
    assert np.abs(m.positions(["a"])[0] - p0).sum() == pytest.approx(6.5)
    m.remove_vehicle("a")
    assert m.on_road() == {"b"}
    assert np.isnan(m.positions(["a", "b"])[0]).all() and np.isfinite(m.positions(["a", "b"])[1]).all()
    with pytest.raises(KeyError):
        m.remove_vehicle("a")
    m.close()


def test_make_mobility_sumo_backend() -> None:
    m = make_mobility(CFG, step_s=0.5, seed=0)  # not started: does not touch libsumo
    assert isinstance(m, SumoMobility) and m.time == 0.0
