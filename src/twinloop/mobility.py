"""Vehicle mobility: SUMO (libsumo, in-process) on the scenario's road network (netgenerate's grid, spider or
random network, or a SUMO .net.xml file), or a numpy grid walk for tests.

Both backends share the `Mobility` protocol. Vehicles never leave on their own: routes are extended before
they run out, so the vehicle count is controlled only by `add_vehicle` / `remove_vehicle`.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import math
import os
import re
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from twinloop.errors import InputError
from twinloop.scenario import JunctionPlacement, LatticePlacement, MobilityConfig, NetworkConfig

VTYPE = "car"
ROUTE_TAIL_EDGES = 2  # extend a route once the vehicle is this many edges (or fewer) from its end
ROUTE_TRIES = 5
DECEL = 4.5  # m/s^2, the vehicle type's


class Mobility(Protocol):
    def start(self) -> None: ...

    def step(self) -> float: ...

    def add_vehicle(
        self, vid: str, position: tuple[float, float] | None = None, speed: float = 0.0
    ) -> None: ...

    def remove_vehicle(self, vid: str) -> None: ...

    def set_speed_factor(self, factor: float) -> None: ...

    def positions(self, vids: Sequence[str]) -> np.ndarray: ...

    def velocities(self, vids: Sequence[str]) -> np.ndarray: ...

    def on_road(self) -> set[str]: ...

    def pending(self) -> set[str]: ...

    def close(self) -> None: ...

    @property
    def time(self) -> float: ...


# ---- network --------------------------------------------------------------------------------------------


def sumo_home() -> Path:
    import sumo

    return Path(sumo.SUMO_HOME)


def sumo_version() -> str:
    return importlib.metadata.version("eclipse-sumo")


def _sumo_env() -> dict[str, str]:
    # without SUMO_HOME the tools print a warning and skip XML validation
    return {**os.environ, "SUMO_HOME": str(sumo_home())}


def default_cache_dir() -> Path:
    return Path(os.environ.get("TWINLOOP_CACHE") or Path.home() / ".cache" / "twinloop")


Bounds = tuple[float, float, float, float]  # x min, y min, x max, y max


class NetworkError(InputError):
    """A road network the project cannot use (missing, not a SUMO network, no road for cars), or RSUs its rule
    cannot place on it."""


def _netgenerate_args(cfg: NetworkConfig) -> list[str]:
    """netgenerate's options for a generated network (type grid, spider or random), but the output file."""
    if cfg.type == "grid":
        shape = ["--grid", "--grid.number", str(cfg.grid_number), "--grid.length", str(cfg.grid_length_m)]
    elif cfg.type == "spider":
        sp = cfg.spider
        shape = [
            "--spider", "--spider.arm-number", str(sp.arms), "--spider.circle-number", str(sp.circles),
            "--spider.space-radius", str(sp.space_m), "--spider.omit-center", str(sp.omit_center).lower(),
        ]  # fmt: skip
    else:
        r = cfg.random
        shape = [
            "--rand", "--rand.iterations", str(r.iterations), "--rand.min-distance", str(r.min_distance_m),
            "--rand.max-distance", str(r.max_distance_m), "--rand.min-angle", str(r.min_angle_deg),
            "--rand.connectivity", str(r.connectivity), "--bidi-probability", str(r.bidi_probability),
        ]  # fmt: skip
    return shape + [
        "--default.lanenumber", str(cfg.lanes),
        "--default.speed", str(cfg.speed_mps),
        "--tls.guess", "true" if cfg.traffic_lights else "false",
        "--seed", str(cfg.random.seed if cfg.type == "random" else 0),
    ]  # fmt: skip


def network_path(cfg: NetworkConfig, cache_dir: Path | None = None) -> Path:
    """The .net.xml of `cfg`: a file network's own file, else netgenerate's, generated once and cached."""
    if cfg.type == "file":
        if not cfg.file.is_file():
            raise NetworkError(f"no network file {cfg.file}")
        return cfg.file
    args = _netgenerate_args(cfg)
    version = sumo_version()
    key = json.dumps({"netgenerate": args, "sumo": version})
    digest = hashlib.sha256(key.encode()).hexdigest()[:12]
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache_dir / f"{cfg.type}-{digest}-sumo{version}.net.xml"
    if path.exists():
        return path

    cache_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=cache_dir)
    os.close(fd)
    tmp = Path(tmp_name)
    cmd = [str(sumo_home() / "bin" / "netgenerate"), *args, "--output-file", str(tmp)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, env=_sumo_env())
        if proc.returncode != 0:
            raise RuntimeError(
                f"netgenerate failed (exit {proc.returncode}): {' '.join(cmd)}\n{proc.stderr.strip()}"
            )
        # netgenerate always writes a header comment with a timestamp and the output file name;
        # drop it so the cached file is byte-identical between runs
        text = tmp.read_text()
        text = re.sub(r"<!-- generated on .*?-->\n*", "", text, count=1, flags=re.DOTALL)
        tmp.write_text(text)
        os.replace(tmp, path)  # atomic: a concurrent generator either sees nothing or a complete file
    finally:
        tmp.unlink(missing_ok=True)
    return path


@dataclass(frozen=True)
class NetworkInfo:
    """What the project reads of a SUMO network: its extent, and where cars drive and RSUs may stand."""

    bounds: Bounds  # its convBoundary
    edges: tuple[str, ...]  # the drivable edges (`network_info`), sorted
    lanes: tuple[str, ...]  # their lanes that allow passenger cars, sorted
    junctions: tuple[tuple[str, float, float], ...]  # (id, x, y) of those edges' ends, sorted by id


def network_info(path: Path) -> NetworkInfo:
    """The network at `path`, read once per version of the file. Its drivable edges are the largest set of
    normal edges with a lane for passenger cars in which each edge leads to every other, so that a car on one
    always finds a route on (a file's dead ends and cut-off pieces are left out; netgenerate's are one)."""
    stat = Path(path).stat()
    return _read_network(str(path), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=8)
def _read_network(path: str, mtime_ns: int, size: int) -> NetworkInfo:
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise NetworkError(f"{path} is not XML: {exc}") from None
    location = root.find("location")
    if root.tag != "net" or location is None or location.get("convBoundary") is None:
        raise NetworkError(f"{path} is not a SUMO network (no <net> with a <location convBoundary>)")
    x0, y0, x1, y1 = (float(v) for v in location.get("convBoundary").split(","))
    graph, ends, car_lanes = _car_graph(root)
    edges = _largest_strongly_connected(graph)
    if len(edges) < 2:
        raise NetworkError(f"{path} has no roads a passenger car can drive on for ever (no two edges that "
                           "lead to each other on lanes allowing class passenger)")  # fmt: skip
    used = {j for e in edges for j in ends[e]}
    junctions = sorted((j.get("id"), float(j.get("x")), float(j.get("y")))
                       for j in root.iter("junction") if j.get("id") in used)  # fmt: skip
    lanes = sorted(lane for e in edges for lane in car_lanes[e])
    return NetworkInfo((x0, y0, x1, y1), tuple(sorted(edges)), tuple(lanes), tuple(junctions))


def _allows_passenger(lane: ET.Element) -> bool:
    # SUMO's permissions: `allow` lists the classes allowed, else `disallow` the classes refused, else all
    allow, disallow = lane.get("allow"), lane.get("disallow")
    if allow is not None:
        return bool({"passenger", "all"} & set(allow.split()))
    return disallow is None or not {"passenger", "all"} & set(disallow.split())


def _car_graph(
    root: ET.Element,
) -> tuple[dict[str, set[str]], dict[str, tuple[str, str]], dict[str, set[str]]]:
    """Edge -> the edges a car can turn into (connections between car lanes); each edge's junctions; its car
    lanes (normal edges with at least one)."""
    car_lanes, ends = {}, {}
    for edge in root.iter("edge"):
        lanes = {lane.get("id") for lane in edge.iter("lane") if _allows_passenger(lane)}
        if edge.get("function", "normal") == "normal" and lanes:
            car_lanes[edge.get("id")] = lanes
            ends[edge.get("id")] = (edge.get("from"), edge.get("to"))
    every = set().union(*car_lanes.values())
    graph: dict[str, set[str]] = {e: set() for e in ends}
    for c in root.iter("connection"):
        a, b = c.get("from"), c.get("to")
        if f"{a}_{c.get('fromLane')}" in every and f"{b}_{c.get('toLane')}" in every:
            graph[a].add(b)
    return graph, ends, car_lanes


def _largest_strongly_connected(graph: dict[str, set[str]]) -> set[str]:
    """Kosaraju's algorithm, iterative (networks outgrow Python's stack); ties: the first found."""
    order, seen = [], set()  # nodes by finishing time of a depth-first search
    for start in sorted(graph):
        if start in seen:
            continue
        seen.add(start)
        stack = [(start, iter(sorted(graph[start])))]
        while stack:
            node, successors = stack[-1]
            nxt = next((n for n in successors if n not in seen), None)
            if nxt is None:
                stack.pop()
                order.append(node)
            else:
                seen.add(nxt)
                stack.append((nxt, iter(sorted(graph[nxt]))))
    reverse: dict[str, set[str]] = {n: set() for n in graph}
    for a, bs in graph.items():
        for b in bs:
            reverse[b].add(a)
    best, assigned = set(), set()
    for start in reversed(order):  # each search of the reversed graph from here finds one component
        if start in assigned:
            continue
        component, stack = {start}, [start]
        assigned.add(start)
        while stack:
            for m in reverse[stack.pop()] - assigned:
                assigned.add(m)
                component.add(m)
                stack.append(m)
        if len(component) > len(best):
            best = component
    return best


# ---- RSU placement --------------------------------------------------------------------------------------


def rsu_positions(
    rule: LatticePlacement | JunctionPlacement, info: NetworkInfo, n: int
) -> list[tuple[float, float]]:
    """Where `rule` puts servers 0..n-1 on the network `info` describes."""
    if rule.rule == "lattice":
        if rule.rows * rule.cols != n:
            raise NetworkError(f"a {rule.rows} x {rule.cols} lattice places {rule.rows * rule.cols} servers, "
                               f"the scenario lists {n}")  # fmt: skip
        return lattice_positions(info.bounds, rule.rows, rule.cols)
    return spread_junctions(info, n)


def lattice_positions(bounds: Bounds, rows: int, cols: int) -> list[tuple[float, float]]:
    """The centres of `bounds` cut into rows x cols cells, row by row from the lowest y, each by rising x."""
    x0, y0, x1, y1 = bounds
    w, h = (x1 - x0) / cols, (y1 - y0) / rows
    return [(x0 + (c + 0.5) * w, y0 + (r + 0.5) * h) for r in range(rows) for c in range(cols)]


def spread_junctions(info: NetworkInfo, n: int) -> list[tuple[float, float]]:
    """n junctions, greedily farthest apart: first the one nearest the bounding box's centre, then each time
    the one farthest from its nearest pick (ties: the lowest id, as `info.junctions` is sorted by id)."""
    if n > len(info.junctions):
        raise NetworkError(f"the network's roads have {len(info.junctions)} junctions, the scenario lists "
                           f"{n} servers to place on them")  # fmt: skip
    xy = np.array([(x, y) for _, x, y in info.junctions])
    x0, y0, x1, y1 = info.bounds
    picks = [int(np.argmin(np.linalg.norm(xy - ((x0 + x1) / 2, (y0 + y1) / 2), axis=1)))]
    gap = np.linalg.norm(xy - xy[picks[0]], axis=1)  # each junction's distance to its nearest pick
    while len(picks) < n:
        picks.append(int(np.argmax(gap)))  # argmin, argmax: the first index of a tie, the lowest id
        gap = np.minimum(gap, np.linalg.norm(xy - xy[picks[-1]], axis=1))
    return [(float(xy[k, 0]), float(xy[k, 1])) for k in picks]


# ---- SUMO -----------------------------------------------------------------------------------------------

_running: SumoMobility | None = None  # libsumo holds one simulation per process


def _guard(owner: SumoMobility) -> None:
    if _running is not None and _running is not owner:
        raise RuntimeError(
            "libsumo holds one simulation per process; close the running SumoMobility first "
            "(or run the second simulation in another process)"
        )


class SumoMobility:
    """SUMO via libsumo: the scenario's network, one vehicle type, vehicles added and removed explicitly."""

    def __init__(self, cfg: MobilityConfig, step_s: float, seed: int, cache_dir: Path | None = None):
        _guard(self)
        self.cfg = cfg
        self.step_s = float(step_s)
        self.seed = int(seed)
        self.cache_dir = cache_dir
        self.net_file: Path | None = None
        self._started = False
        self._time = 0.0
        self._speed_factor = 1.0

    @property
    def time(self) -> float:
        return self._time

    def start(self) -> None:
        global _running
        import libsumo

        _guard(self)
        if self._started:
            raise RuntimeError("SumoMobility already started")
        if libsumo.simulation.isLoaded():
            raise RuntimeError("libsumo holds one simulation per process; another one (not ours) is loaded")
        self.net_file = network_path(self.cfg.network, self.cache_dir)
        os.environ.setdefault("SUMO_HOME", str(sumo_home()))
        libsumo.start([
            str(sumo_home() / "bin" / "sumo"),
            "--net-file", str(self.net_file),
            "--step-length", str(self.step_s),
            "--seed", str(self.seed),
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--collision.action", "none",
            "--time-to-teleport", "-1",
            "--ignore-route-errors", "true",
        ])  # fmt: skip
        _running = self
        self._started = True
        self.ls = libsumo
        # fresh stream on every start, so start/close/start repeats the same run
        self.rng = np.random.default_rng([self.seed, 0x5EED])
        self._time = libsumo.simulation.getTime()
        self._speed_factor = 1.0
        self._routes: dict[str, tuple[str, ...]] = {}  # vid -> current route, for the cheap extension check
        self._depart_pos: dict[str, float] = {}  # to add a vehicle again that SUMO dropped
        self._n_routes = 0

        libsumo.vehicletype.copy("DEFAULT_VEHTYPE", VTYPE)
        libsumo.vehicletype.setAccel(VTYPE, 2.5)
        libsumo.vehicletype.setDecel(VTYPE, DECEL)
        libsumo.vehicletype.setLength(VTYPE, 4.0)
        libsumo.vehicletype.setMinGap(VTYPE, 2.5)
        libsumo.vehicletype.setMaxSpeed(VTYPE, 50.0)
        # no per-vehicle speed-factor spread: set_speed_factor sets every vehicle's factor exactly
        libsumo.vehicletype.setSpeedDeviation(VTYPE, 0.0)
        info = network_info(self.net_file)
        self._edges = info.edges  # where routes start and end: a car can drive on from any of them
        self._drivable, self._lanes = frozenset(info.edges), info.lanes
        self._segments: tuple[list[str], np.ndarray, np.ndarray, np.ndarray] | None = (
            None  # built when needed
        )

    def close(self) -> None:
        global _running
        if self._started:
            self.ls.close()
            self._started = False
        if _running is self:
            _running = None

    def __enter__(self) -> SumoMobility:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def step(self) -> float:
        ls = self.ls
        ls.simulationStep()
        self._time = ls.simulation.getTime()
        for vid in ls.simulation.getArrivedIDList():  # should not happen; keep the bookkeeping honest
            self._routes.pop(vid, None)
            self._depart_pos.pop(vid, None)
        on_road, waiting = ls.vehicle.getIDList(), ls.simulation.getPendingVehicles()
        if len(on_road) + len(waiting) < len(self._routes):
            # SUMO discarded a vehicle it judged impossible to insert: add it again, standing, on the best lane
            for vid in sorted(set(self._routes) - set(on_road) - set(waiting)):
                self._insert(vid, None, self._depart_pos[vid], 0.0)
        for vid in on_road:
            route = self._routes[vid]
            if len(route) - 1 - ls.vehicle.getRouteIndex(vid) <= ROUTE_TAIL_EDGES:
                self._extend_route(vid)
        return self._time

    # -- routes --
    def _random_edge(self, exclude: str) -> str:
        while True:
            edge = self._edges[self.rng.integers(len(self._edges))]
            if edge != exclude:
                return edge

    def _segment(self, start: str) -> tuple[str, ...]:
        """Route from `start` to a random edge (start included); empty if none found."""
        for _ in range(ROUTE_TRIES):
            edges = self.ls.simulation.findRoute(start, self._random_edge(start), vType=VTYPE).edges
            if len(edges) >= 2:
                return tuple(edges)
        return ()

    def _new_route(self, start: str) -> tuple[str, ...]:
        route = (start,)
        for _ in range(self.cfg.route_waypoints):
            seg = self._segment(route[-1])
            route += seg[1:]
        if len(route) < 2:
            raise RuntimeError(f"no route of >= 2 edges from edge {start}")
        return route

    def _extend_route(self, vid: str) -> None:
        route = self._routes[vid]
        idx = self.ls.vehicle.getRouteIndex(vid)  # on a junction: the edge before it
        seg = self._segment(route[-1])
        if not seg:
            return  # try again next step
        # setRoute takes the route from the current edge on, but SUMO keeps the passed edges in front
        self.ls.vehicle.setRoute(vid, route[idx:] + seg[1:])
        self._routes[vid] = route + seg[1:]

    # -- vehicles --
    def add_vehicle(self, vid: str, position: tuple[float, float] | None = None, speed: float = 0.0) -> None:
        ls = self.ls
        if vid in self._routes:
            raise ValueError(f"vehicle {vid!r} already exists")
        if position is None:
            edge = self._edges[self.rng.integers(len(self._edges))]
            lane = None
            pos = float(self.rng.uniform(0.0, 1.0)) * ls.lane.getLength(f"{edge}_0")
        else:
            x, y = float(position[0]), float(position[1])
            edge, pos, lane = ls.simulation.convertRoad(x, y, False, "passenger")
            # near a junction centre the nearest lane is an internal one, where vehicles cannot depart:
            # follow its links to the first normal lane and depart at its start
            lane_id = f"{edge}_{lane}"
            while lane_id.startswith(":"):
                lane_id = ls.lane.getLinks(lane_id)[0][0]
                pos = 0.0
            # no route leads on from a dead end or cut-off piece of a file network: take the nearest that does
            if ls.lane.getEdgeID(lane_id) not in self._drivable:
                lane_id, pos = self._nearest_lane(x, y)
            edge, lane = ls.lane.getEdgeID(lane_id), int(lane_id.rsplit("_", 1)[1])
        route = self._new_route(edge)
        if lane is not None:
            leads_to = {ls.lane.getEdgeID(link[0]) for link in ls.lane.getLinks(f"{edge}_{lane}")}
            if route[1] not in leads_to:  # SUMO may drop such a vehicle ("too many lane changes required")
                lane = None
        self._routes[vid] = route
        self._insert(vid, lane, pos, speed)

    def _nearest_lane(self, x: float, y: float) -> tuple[str, float]:
        """The drivable car lane nearest (x, y), and how far along it the nearest point is."""
        if self._segments is None:
            self._segments = self._lane_segments()
        ids, start, end, offset = self._segments
        d = end - start
        t = ((np.array([x, y]) - start) * d).sum(axis=1) / np.maximum((d * d).sum(axis=1), 1e-12)
        t = np.clip(t, 0.0, 1.0)
        k = int(np.argmin(np.linalg.norm(start + t[:, None] * d - (x, y), axis=1)))
        return ids[k], float(offset[k] + t[k] * np.linalg.norm(d[k]))

    def _lane_segments(self) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
        """Every straight piece of every drivable car lane: its lane, start, end, distance along the lane."""
        ids, start, end, offset = [], [], [], []
        for lane in self._lanes:
            shape = np.array(self.ls.lane.getShape(lane), dtype=float)
            piece = np.linalg.norm(np.diff(shape, axis=0), axis=1)
            ids += [lane] * len(piece)
            start.append(shape[:-1])
            end.append(shape[1:])
            offset.append(np.cumsum(piece) - piece)
        return ids, np.concatenate(start), np.concatenate(end), np.concatenate(offset)

    def _insert(self, vid: str, lane: int | None, pos: float, speed: float) -> None:
        ls = self.ls
        route = self._routes[vid]
        lane_id = f"{route[0]}_{lane or 0}"
        length = ls.lane.getLength(lane_id)
        pos = min(max(pos, 0.0), max(length - 5.0, 0.0))
        # SUMO refuses to insert a vehicle that could not stop before the lane end (red light, yield) and
        # drops it for good ("will not be able to depart"); so cap the speed to one that can stop:
        # v*dt + v^2/(2b) <= distance to the lane end (measured threshold, slightly conservative)
        gap = max(length - pos - 1.0, 0.0)
        v_stop = DECEL * (math.sqrt(self.step_s**2 + 2.0 * gap / DECEL) - self.step_s)
        depart_speed = min(max(speed, 0.0), ls.lane.getMaxSpeed(lane_id) * self._speed_factor, v_stop)
        rid = f"r{self._n_routes}"
        self._n_routes += 1
        ls.route.add(rid, route)
        ls.vehicle.add(
            vid, rid, typeID=VTYPE, depart="now",
            departLane="best" if lane is None else str(lane), departPos=f"{pos:.2f}", departSpeed=f"{depart_speed:.2f}",
        )  # fmt: skip
        ls.vehicle.setSpeedFactor(vid, self._speed_factor)  # also works before insertion
        self._depart_pos[vid] = pos

    def remove_vehicle(self, vid: str) -> None:
        if vid not in self._routes:
            raise KeyError(f"unknown vehicle {vid!r}")
        self.ls.vehicle.remove(vid)  # also drops a vehicle still waiting for insertion
        del self._routes[vid], self._depart_pos[vid]

    def set_speed_factor(self, factor: float) -> None:
        self._speed_factor = float(factor)
        for vid in self._routes:
            self.ls.vehicle.setSpeedFactor(vid, self._speed_factor)

    def on_road(self) -> set[str]:
        return set(self.ls.vehicle.getIDList())

    def pending(self) -> set[str]:
        # getPendingVehicles() misses vehicles added since the last step, so derive it from our own list
        return set(self._routes) - self.on_road()

    def positions(self, vids: Sequence[str]) -> np.ndarray:
        out = np.full((len(vids), 2), np.nan)
        present = self.on_road()
        for i, vid in enumerate(vids):
            if vid in present:
                out[i] = self.ls.vehicle.getPosition(vid)
        return out

    def velocities(self, vids: Sequence[str]) -> np.ndarray:
        out = np.full((len(vids), 2), np.nan)
        present = self.on_road()
        for i, vid in enumerate(vids):
            if vid in present:
                v = self.ls.vehicle.getSpeed(vid)
                a = math.radians(self.ls.vehicle.getAngle(vid))  # SUMO: degrees clockwise from north
                out[i] = (v * math.sin(a), v * math.cos(a))
        return out


# ---- grid walk ------------------------------------------------------------------------------------------

_DIRS = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


class GridWalkMobility:
    """Pure-numpy stand-in for unit tests only: not a traffic model.

    Vehicles drive along the grid lines of the network config at speed_mps * speed factor, turn at random
    (seeded) at junctions, never reverse and never leave the grid. Insertion is immediate (pending() is
    always empty); add_vehicle's `speed` is ignored.
    """

    def __init__(self, cfg: MobilityConfig, step_s: float, seed: int):
        self.cfg = cfg
        self.step_s = float(step_s)
        self.seed = int(seed)
        self.spacing = cfg.network.grid_length_m
        self.size = (cfg.network.grid_number - 1) * self.spacing
        self.start()

    @property
    def time(self) -> float:
        return self._steps * self.step_s

    def start(self) -> None:
        self.rng = np.random.default_rng([self.seed, 0x5EED])
        self._steps = 0
        self._speed_factor = 1.0
        self._ids: list[str] = []
        self._pos = np.zeros((0, 2))
        self._dir = np.zeros((0, 2))
        self._target = np.zeros((0, 2))  # next junction on the current grid line

    def close(self) -> None:
        self.start()

    def _inside(self, p: np.ndarray) -> bool:
        return bool(np.all(p >= -1e-9) and np.all(p <= self.size + 1e-9))

    def _random_dir(self, junction: np.ndarray, came: np.ndarray | None) -> np.ndarray:
        options = [d for d in _DIRS if self._inside(junction + d * self.spacing)]
        if came is not None and len(options) > 1:
            options = [d for d in options if not np.array_equal(d, -came)]
        return options[self.rng.integers(len(options))]

    def step(self) -> float:
        self._steps += 1
        rem = np.full(len(self._ids), self.cfg.network.speed_mps * self._speed_factor * self.step_s)
        while np.any(rem > 0):
            dist = np.abs(self._target - self._pos).sum(axis=1)
            reach = (rem > 0) & (rem >= dist)
            move = (rem > 0) & ~reach
            self._pos[move] += self._dir[move] * rem[move, None]
            rem[move] = 0.0
            for i in np.flatnonzero(reach):
                rem[i] -= dist[i]
                self._pos[i] = self._target[i]
                self._dir[i] = self._random_dir(self._pos[i], self._dir[i])
                self._target[i] = self._pos[i] + self._dir[i] * self.spacing
        return self.time

    def add_vehicle(self, vid: str, position: tuple[float, float] | None = None, speed: float = 0.0) -> None:
        if vid in self._ids:
            raise ValueError(f"vehicle {vid!r} already exists")
        n, L = self.cfg.network.grid_number, self.spacing
        if position is None:
            junction = self.rng.integers(n, size=2) * L
            d = self._random_dir(junction, None)
            pos, target = junction + d * L * self.rng.uniform(), junction + d * L
        else:
            p = np.clip(np.asarray(position, dtype=float), 0.0, self.size)
            snapped = np.round(p / L) * L
            axis = int(np.argmin(np.abs(p - snapped)))  # snap the coordinate nearest to a grid line
            pos = p.copy()
            pos[axis] = snapped[axis]
            along = 1 - axis
            c = pos[along]
            lo, hi = math.floor(c / L + 1e-9) * L, math.ceil(c / L - 1e-9) * L
            ahead = {+1: hi if hi > c else c + L, -1: lo if lo < c else c - L}  # next junction each way
            signs = [s for s in (+1, -1) if 0.0 <= ahead[s] <= self.size]
            s = signs[self.rng.integers(len(signs))]
            d = np.zeros(2)
            d[along] = s
            target = pos.copy()
            target[along] = ahead[s]
        self._ids.append(vid)
        self._pos = np.vstack([self._pos, pos])
        self._dir = np.vstack([self._dir, d])
        self._target = np.vstack([self._target, target])

    def remove_vehicle(self, vid: str) -> None:
        if vid not in self._ids:
            raise KeyError(f"unknown vehicle {vid!r}")
        i = self._ids.index(vid)
        del self._ids[i]
        self._pos = np.delete(self._pos, i, axis=0)
        self._dir = np.delete(self._dir, i, axis=0)
        self._target = np.delete(self._target, i, axis=0)

    def set_speed_factor(self, factor: float) -> None:
        self._speed_factor = float(factor)

    def on_road(self) -> set[str]:
        return set(self._ids)

    def pending(self) -> set[str]:
        return set()

    def _rows(self, vids: Sequence[str], values: np.ndarray) -> np.ndarray:
        index = {vid: i for i, vid in enumerate(self._ids)}
        out = np.full((len(vids), 2), np.nan)
        for k, vid in enumerate(vids):
            if vid in index:
                out[k] = values[index[vid]]
        return out

    def positions(self, vids: Sequence[str]) -> np.ndarray:
        return self._rows(vids, self._pos)

    def velocities(self, vids: Sequence[str]) -> np.ndarray:
        return self._rows(vids, self._dir * self.cfg.network.speed_mps * self._speed_factor)


def make_mobility(cfg: MobilityConfig, step_s: float, seed: int) -> Mobility:
    if cfg.backend == "sumo":
        return SumoMobility(cfg, step_s, seed)
    if cfg.backend == "grid-walk":
        return GridWalkMobility(cfg, step_s, seed)
    raise ValueError(f"unknown mobility backend {cfg.backend!r}")
