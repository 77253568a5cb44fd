"""Vehicle mobility: SUMO (libsumo, in-process) on a generated grid network, or a numpy grid walk for tests.

Both backends share the `Mobility` protocol. Vehicles never leave on their own: routes are extended before
they run out, so the vehicle count is controlled only by `add_vehicle` / `remove_vehicle`.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import math
import os
import re
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from twinloop.scenario import MobilityConfig, NetworkConfig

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


def network_path(cfg: NetworkConfig, cache_dir: Path | None = None) -> Path:
    """Generate (once) the grid network described by `cfg`; returns the cached .net.xml path."""
    version = sumo_version()
    key = json.dumps({"net": cfg.model_dump(), "sumo": version}, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:12]
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = cache_dir / f"grid-{digest}-sumo{version}.net.xml"
    if path.exists():
        return path

    cache_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=cache_dir)
    os.close(fd)
    tmp = Path(tmp_name)
    cmd = [
        str(sumo_home() / "bin" / "netgenerate"),
        "--grid",
        "--grid.number", str(cfg.grid_number),
        "--grid.length", str(cfg.grid_length_m),
        "--default.lanenumber", str(cfg.lanes),
        "--default.speed", str(cfg.speed_mps),
        "--tls.guess", "true" if cfg.traffic_lights else "false",
        "--seed", "0",
        "--output-file", str(tmp),
    ]  # fmt: skip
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


# ---- SUMO -----------------------------------------------------------------------------------------------

_running: SumoMobility | None = None  # libsumo holds one simulation per process


def _guard(owner: SumoMobility) -> None:
    if _running is not None and _running is not owner:
        raise RuntimeError(
            "libsumo holds one simulation per process; close the running SumoMobility first "
            "(or run the second simulation in another process)"
        )


class SumoMobility:
    """SUMO via libsumo: a grid network, one vehicle type, vehicles added and removed explicitly."""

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
        self._edges = sorted(e for e in libsumo.edge.getIDList() if not e.startswith(":"))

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
            edge, lane = ls.lane.getEdgeID(lane_id), int(lane_id.rsplit("_", 1)[1])
        route = self._new_route(edge)
        if lane is not None:
            leads_to = {ls.lane.getEdgeID(link[0]) for link in ls.lane.getLinks(f"{edge}_{lane}")}
            if route[1] not in leads_to:  # SUMO may drop such a vehicle ("too many lane changes required")
                lane = None
        self._routes[vid] = route
        self._insert(vid, lane, pos, speed)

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
