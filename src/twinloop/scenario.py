"""Scenario as data: typed, validated YAML describing servers, channel, tasks, phases, agents and the twin.

Every number the simulation uses comes from here. `load_scenario("paper")` loads a shipped file,
`load_scenario(path)` any YAML file; a bad file raises `ScenarioError` naming the field.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

if TYPE_CHECKING:
    from twinloop.mobility import NetworkInfo  # mobility imports this module

SCENARIO_DIR = Path(__file__).parent / "scenarios"


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the offending field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ChannelConfig(_Strict):
    tx_power_dbm: float = 30.0
    noise_power_w: float = Field(1e-13, gt=0)
    path_loss_exponent: float = Field(4.0, gt=0)
    bandwidth_hz: float = Field(1.0e6, gt=0)
    reference_distance_m: float = Field(1.0, gt=0)


class ServerConfig(_Strict):
    x: float
    y: float
    rate_hz: float = Field(gt=0)


class TaskTemplate(_Strict):
    name: str
    demand_mean: float = Field(gt=0, description="cycles")
    demand_std: float = Field(ge=0)
    data_mean: float = Field(gt=0, description="bits")
    data_std: float = Field(ge=0)


class TaskConfig(_Strict):
    templates: list[TaskTemplate] = Field(min_length=1)
    demand_floor: float = Field(1e5, gt=0, description="Gaussian draws are clipped here before the multiplier")
    data_floor: float = Field(1e3, gt=0)
    first_task_mean_s: float | None = Field(
        None, gt=0, description="mean wait for a vehicle's first task; null = the phase mean"
    )
    arrival_clock: Literal["step", "exact"] = Field(
        "exact",
        description="step: next arrival drawn from the step the task fired (reference, ~3 % fewer tasks); "
        "exact: from its scheduled time (a true Poisson process, quantised only for firing)",
    )


class VehicleConfig(_Strict):
    local_rate_min_hz: float = Field(gt=0)
    local_rate_max_hz: float = Field(gt=0)
    newcomer_init: Literal["cold", "clone"] = Field(
        "cold", description="agent of a vehicle that joins mid-run: fresh, or a copy of a seeded-random peer"
    )


class Phase(_Strict):
    name: str
    start_s: float = Field(ge=0)
    end_s: float
    vehicles: int = Field(ge=1)
    arrival_mean_s: float = Field(gt=0, description="per-vehicle mean inter-arrival time")
    weights: list[float] = Field(description="task-template weights, one per template")
    speed_factor: float = Field(1.0, gt=0)
    demand_multiplier: float = Field(1.0, gt=0)
    data_multiplier: float = Field(1.0, gt=0)
    server_rates_hz: dict[int, float] = Field(
        default_factory=dict, description="server index -> rate during this phase; others keep their base rate"
    )
    twin_triggers: bool = Field(True, description="whether the scheduled DT triggers fire in this phase")


class SpiderNetwork(_Strict):
    """netgenerate --spider: `arms` straight roads from the centre and `circles` rings, `space_m` apart."""

    arms: int = Field(8, ge=3)
    circles: int = Field(5, ge=1)
    space_m: float = Field(200.0, gt=0, description="distance between neighbouring rings")
    omit_center: bool = Field(False, description="no junction at the centre: the arms start at ring 1")


class RandomNetwork(_Strict):
    """netgenerate --rand: a network grown edge by edge from netgenerate's own stream."""

    iterations: int = Field(100, ge=1, description="edges added")
    seed: int = Field(0, ge=0, description="netgenerate --seed: one network per scenario, whatever the seed")
    min_distance_m: float = Field(100.0, gt=0, description="shortest edge")
    max_distance_m: float = Field(250.0, gt=0, description="longest edge")
    min_angle_deg: float = Field(45.0, ge=0, lt=180, description="smallest angle between roads at a junction")
    connectivity: float = Field(0.95, ge=0, le=1, description="probability that a road goes on at a junction")
    bidi_probability: float = Field(1.0, ge=0, le=1, description="probability that a road is two-way")

    @model_validator(mode="after")
    def _check(self) -> RandomNetwork:
        if self.max_distance_m < self.min_distance_m:
            raise ValueError("max_distance_m must be >= min_distance_m")
        return self


class LatticePlacement(_Strict):
    """Server i at the centre of cell i of the network's bounding box cut into rows x cols equal cells,
    counted row by row from the lowest y, each row by rising x (the shipped grids' RSUs: rows = cols = 4)."""

    rule: Literal["lattice"]
    rows: int = Field(ge=1)
    cols: int = Field(ge=1)


class JunctionPlacement(_Strict):
    """Servers on junctions spread over the network: server 0 on the junction nearest the bounding box's
    centre, each next one on the junction farthest from the servers placed before it (ties: the lowest id)."""

    rule: Literal["junctions"]


class NetworkConfig(_Strict):
    """The road network: netgenerate's grid (the default), spider or random network, or a SUMO .net.xml file.
    Each type reads its own fields (grid_*, spider, random or file); lanes, speed_mps and traffic_lights are
    netgenerate's for every generated type."""

    type: Literal["grid", "spider", "random", "file"] = "grid"
    grid_number: int = Field(11, ge=2, description="type grid: junctions per side")
    grid_length_m: float = Field(200.0, gt=0, description="type grid: block length")
    spider: SpiderNetwork = SpiderNetwork()
    random: RandomNetwork = RandomNetwork()
    file: Path | None = Field(None, description="type file: a SUMO .net.xml, relative to the scenario file")
    lanes: int = Field(3, ge=1)
    speed_mps: float = Field(13.0, gt=0)
    traffic_lights: bool = True
    rsu_placement: Annotated[LatticePlacement | JunctionPlacement, Field(discriminator="rule")] | None = (
        Field(None, description="places every server listed without x and y; null: each server gives its own")
    )

    @field_validator("file")
    @classmethod
    def _absolute(cls, path: Path | None, info: ValidationInfo) -> Path | None:
        # a resolved scenario (DIR/scenario.yaml, run.json) is read from elsewhere: keep the path absolute
        if path is None or path.is_absolute():
            return path
        base = (info.context or {}).get("base_dir") or Path.cwd()
        return Path(base, path).resolve()

    @model_validator(mode="after")
    def _check(self) -> NetworkConfig:
        if (self.type == "file") != (self.file is not None):
            raise ValueError("file names the network of type file, and only of that type")
        if self.file is not None and not self.file.name.endswith(".net.xml"):
            raise ValueError(f"file must be a SUMO network (.net.xml), got {self.file.name}")
        return self


class MobilityConfig(_Strict):
    backend: Literal["sumo", "grid-walk"] = Field(
        "sumo", description="grid-walk is a numpy stand-in for unit tests only"
    )
    network: NetworkConfig = NetworkConfig()
    route_waypoints: int = Field(8, ge=1, description="random way-points chained into each vehicle's route")
    count_control_after_s: float = Field(0.0, ge=0, description="vehicle-count control starts at this time")

    @model_validator(mode="after")
    def _check(self) -> MobilityConfig:
        if self.backend == "grid-walk" and self.network.type != "grid":
            raise ValueError(f"backend grid-walk walks a grid, not a network of type {self.network.type}")
        return self


class AgentConfig(_Strict):
    """D3QN hyper-parameters (defaults: the reference's agent_pt.yaml)."""

    hidden: int = 256
    head_hidden: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-5
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    gamma: float = Field(0.95, ge=0, le=1)
    buffer_size: int = Field(1000, ge=1)
    batch_size: int = Field(32, ge=1)
    learning_starts: int = Field(32, ge=1)
    grad_clip_norm: float = Field(8.0, gt=0)
    target_tau: float = Field(0.01, gt=0, le=1, description="Polyak factor of the soft target update per step")
    temperature_start: float = Field(1.0, gt=0)
    temperature_min: float = Field(0.1, gt=0)
    temperature_decay: float = Field(0.985, gt=0, le=1, description="per gradient step, physical side")
    init_gain: float = math.sqrt(2.0)
    server_feature_order: Literal["load_rate_uplink", "rate_load_uplink"] = Field(
        "load_rate_uplink", description="per-server feature order in the state (reference vs paper eq. 7)"
    )
    norm_local_rate_hz: float = 8e8
    norm_load_cycles: float = 1e9
    norm_data_bits: float = 5e7
    norm_demand_cycles: float = 5e9
    norm_server_rate_hz: float = 3.6e9
    norm_uplink_bps: float = 8e6

    @model_validator(mode="after")
    def _check(self) -> AgentConfig:
        if self.batch_size > self.buffer_size:
            raise ValueError("batch_size must not exceed buffer_size")
        if self.learning_starts < self.batch_size:
            raise ValueError("learning_starts must be >= batch_size")
        return self


class TwinScenario(_Strict):
    """One what-if scenario the twin runs; factors multiply the snapshot's values."""

    name: str
    speed: float = Field(1.0, gt=0)
    demand: float = Field(1.0, gt=0)
    data: float = Field(1.0, gt=0)
    perturb: float = Field(
        0.0, ge=0, lt=1, description="if > 0, each factor is additionally drawn from U[1-p, 1+p] (seeded)"
    )


class TwinBias(_Strict):
    """How wrong the twin's world is, on purpose: each factor multiplies the twin's value of one parameter (1: as
    the twin would have it; a sensitivity grid moves one). Applied in `twinloop.twin.twin_world`, both engines."""

    server_rate: float = Field(1.0, gt=0, le=100, description="every RSU's service rate")
    arrival_rate: float = Field(1.0, gt=0, le=100, description="tasks per second per vehicle (1 / arrival mean)")
    cycles: float = Field(1.0, gt=0, le=100, description="each task's CPU cycles (the demand multiplier)")
    data: float = Field(1.0, gt=0, le=100, description="each task's input size (the data multiplier)")
    fleet: float = Field(1.0, gt=0, le=10, description="the vehicle count the twin holds its fleet at")


class TwinConfig(_Strict):
    trigger_offsets_s: dict[int, list[float]] = Field(
        description="k -> offsets (s) after each phase start at which the twin is triggered"
    )
    t_dt_s: float = Field(500.0, gt=0, description="simulated seconds per twin scenario")
    speedup: float = Field(
        25.0, gt=0, description="twin sim-s per physical sim-s; sync lands t_dt_total / speedup after trigger"
    )
    physical_while_training: Literal["runs", "paused"] = Field(
        "runs", description="runs: the physical side goes on learning online while the twin trains (the paper); "
        "paused: it stops at the trigger until the sync lands (an ablation: the sync then costs no physical time)"
    )
    temperature_decay: float = Field(0.95, gt=0, le=1)
    sync_carries: Literal["weights", "full"] = Field(
        "full", description="weights: online+target nets; full: also Adam state and replay buffer"
    )
    mirror_task_multipliers: bool = Field(True, description="copy demand/data multipliers into the twin")
    mirror_speed_factor: bool = Field(True, description="copy the vehicles' speed factor into the twin")
    multi_scenarios: list[TwinScenario] = Field(min_length=1)
    bias: TwinBias = Field(default_factory=TwinBias, description="multiply the twin's parameters (sensitivity)")
    knowledge: Literal["oracle", "estimated"] = Field(
        "oracle", description="oracle: the twin's world holds Phi's true parameters; estimated: only what the "
        "physical side emitted over the last estimate_window_s (twinloop.estimate)")
    estimate_window_s: float = Field(100.0, gt=0, le=3600, description="estimated: the observations' window")
    predict_window_s: float = Field(100.0, gt=0, le=3600, description="each job predicts the latency of this "
                                    "long after its sync (twinloop.twin.predict: played from Phi, agents synced)")

    @model_validator(mode="after")
    def _check(self) -> TwinConfig:
        for k, offs in self.trigger_offsets_s.items():
            if len(offs) != k:
                raise ValueError(f"trigger_offsets_s[{k}] must list exactly {k} offsets, got {len(offs)}")
            if any(o < 0 for o in offs) or sorted(offs) != list(offs):
                raise ValueError(f"trigger_offsets_s[{k}] must be non-negative and ascending")
        return self


class DetectorThresholds(_Strict):
    """Per feature, the relative change of a window against the reference window that fires the detector."""

    demand: float = Field(0.12, gt=0, description="mean task demand (cycles)")
    data: float = Field(0.2, gt=0, description="mean task size (bits)")
    arrival_rate: float = Field(0.12, gt=0, description="tasks per second per vehicle")
    capacity: float = Field(0.05, gt=0, description="total RSU rate")
    vehicles: float = Field(0.08, gt=0, description="mean vehicle count")
    latency: float = Field(1.0, gt=0, description="mean task latency")


class DetectorConfig(_Strict):
    """The change detector of `dt-detect` (both engines): windows of the observed task streams only."""

    window_s: float = Field(
        50.0, gt=0, description="simulated seconds summarised per window (a time scale leaves it as it is)"
    )
    thresholds: DetectorThresholds = DetectorThresholds()
    cooldown_s: float = Field(100.0, ge=0, description="no detection within this long after the last one")
    min_tasks: int = Field(40, ge=1, description="a window with fewer tasks is not summarised (too noisy)")


class OutageConfig(_Strict):
    """Unannounced RSU outages: no phase marks them, so a trigger schedule cannot know when they come. Each run
    draws them from its own seeded stream: `count` outages, each of one RSU drawn uniformly, starting uniformly in
    [earliest_s, latest_s - duration_s]; during one the RSU works at `rate_factor` of its phase's rate."""

    count: int = Field(ge=1)
    duration_s: float = Field(gt=0)
    rate_factor: float = Field(gt=0, le=1, description="the RSU's rate during an outage, as a fraction")
    earliest_s: float = Field(ge=0)
    latest_s: float

    @model_validator(mode="after")
    def _window(self) -> OutageConfig:
        if self.latest_s - self.duration_s < self.earliest_s:
            raise ValueError("an outage must fit between earliest_s and latest_s")
        return self


FAILURE_RATE_FACTOR = 0.05  # an RSU that fails works at this fraction of its rate (the shipped outages scenario's)


class Failure(_Strict):
    """One RSU failing at a known time (not in the paper; a what-if made real, twinloop.whatif): in [start_s, end_s)
    it works at `rate_factor` of its phase's rate, as in an outage."""

    server: int = Field(ge=0)
    start_s: float = Field(ge=0)
    end_s: float
    rate_factor: float = Field(FAILURE_RATE_FACTOR, gt=0, le=1)

    @model_validator(mode="after")
    def _order(self) -> Failure:
        if self.end_s <= self.start_s:
            raise ValueError("a failure must end after it starts")
        return self


class RandomPolicyConfig(_Strict):
    local_probability: float = Field(1.0 / 17.0, ge=0, le=1)


class Scenario(_Strict):
    name: str
    description: str = ""
    step_s: float = Field(0.5, gt=0)
    channel: ChannelConfig = ChannelConfig()
    servers: list[ServerConfig] = Field(min_length=1)
    vehicles: VehicleConfig
    tasks: TaskConfig
    phases: list[Phase] = Field(min_length=1)
    mobility: MobilityConfig = MobilityConfig()
    agent: AgentConfig = AgentConfig()
    twin: TwinConfig
    detector: DetectorConfig = DetectorConfig()
    outages: OutageConfig | None = None
    failures: list[Failure] = Field(default_factory=list, max_length=1024)
    random_policy: RandomPolicyConfig = RandomPolicyConfig()
    policies: dict[str, dict[str, bool | int | float | str]] = Field(
        default_factory=dict, description="a plug-in policy's hyper-parameters by its registered name; the policy "
        "validates its own (twinloop.policies.policy_params)")

    @model_validator(mode="after")
    def _check(self) -> Scenario:
        n_templates = len(self.tasks.templates)
        if self.vehicles.local_rate_max_hz < self.vehicles.local_rate_min_hz:
            raise ValueError("vehicles.local_rate_max_hz must be >= local_rate_min_hz")
        prev_end = 0.0
        for i, ph in enumerate(self.phases):
            where = f"phases[{i}] ({ph.name})"
            if ph.start_s != prev_end:
                raise ValueError(f"{where}: start_s {ph.start_s} must equal the previous phase's end {prev_end}")
            if ph.end_s <= ph.start_s:
                raise ValueError(f"{where}: end_s must be after start_s")
            if len(ph.weights) != n_templates:
                raise ValueError(f"{where}: weights has {len(ph.weights)} entries, tasks.templates has {n_templates}")
            if any(w < 0 for w in ph.weights) or sum(ph.weights) <= 0:
                raise ValueError(f"{where}: weights must be non-negative with a positive sum")
            for idx in ph.server_rates_hz:
                if not 0 <= idx < len(self.servers):
                    raise ValueError(f"{where}: server_rates_hz names server {idx}, only 0..{len(self.servers) - 1} exist")
            if any(r <= 0 for r in ph.server_rates_hz.values()):
                raise ValueError(f"{where}: server rates must be positive")
            prev_end = ph.end_s
        if self.agent.temperature_min > self.agent.temperature_start:
            raise ValueError("agent.temperature_min must be <= temperature_start")
        if bad := sorted({f.server for f in self.failures if f.server >= len(self.servers)}):
            raise ValueError(f"failures name server(s) {bad}, only 0..{len(self.servers) - 1} exist")
        return self

    # ---- derived quantities -------------------------------------------------------------
    @property
    def duration_s(self) -> float:
        return self.phases[-1].end_s

    @property
    def last_tick(self) -> int:
        """The last tick a run reaches (one tick per step_s); services reject messages for later ticks."""
        return math.ceil(self.duration_s / self.step_s - 1e-9) + 1

    @property
    def n_servers(self) -> int:
        return len(self.servers)

    @property
    def n_actions(self) -> int:
        return len(self.servers) + 1

    @property
    def state_dim(self) -> int:
        return 4 + 3 * len(self.servers)

    def phase_index(self, t: float) -> int:
        """Phase active at time t: start <= t < end; after the last phase ends, the last stays active."""
        for i, ph in enumerate(self.phases):
            if t < ph.end_s:
                return i
        return len(self.phases) - 1

    @property
    def peak_vehicles(self) -> int:
        """The largest fleet of any phase."""
        return max(p.vehicles for p in self.phases)

    def trigger_times(self, k: int) -> list[float]:
        """Scheduled twin trigger times for k triggers per phase (phases with twin_triggers only)."""
        if k not in self.twin.trigger_offsets_s:
            raise ScenarioError(f"twin.trigger_offsets_s has no entry for k={k} (have {sorted(self.twin.trigger_offsets_s)})")
        times = []
        for ph in self.phases:
            if ph.twin_triggers:
                times += [ph.start_s + o for o in self.twin.trigger_offsets_s[k] if ph.start_s + o < ph.end_s]
        return times

    def scaled(self, factor: float) -> Scenario:
        """Shrink every phase, trigger offset, outage and T_DT by `factor` (0 < factor <= 1) for quick runs."""
        if not 0 < factor <= 1:
            raise ScenarioError(f"time scale must be in (0, 1], got {factor}")
        if factor == 1:
            return self
        data = self.model_dump()
        for ph in data["phases"]:
            ph["start_s"] *= factor
            ph["end_s"] *= factor
        tw = data["twin"]
        tw["trigger_offsets_s"] = {k: [o * factor for o in v] for k, v in tw["trigger_offsets_s"].items()}
        tw["t_dt_s"] *= factor
        tw["estimate_window_s"] *= factor
        tw["predict_window_s"] *= factor
        data["mobility"]["count_control_after_s"] *= factor
        for failure in data["failures"]:
            failure["start_s"] *= factor
            failure["end_s"] *= factor
        if data["outages"] is not None:
            for key in ("duration_s", "earliest_s", "latest_s"):
                data["outages"][key] *= factor
        data["name"] = f"{self.name}@{factor:g}"
        return Scenario.model_validate(data)


def _format_error(err: ValidationError, source: str) -> str:
    lines = [f"invalid scenario {source}:"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        lines.append(f"  {loc}: {e['msg']}")
    return "\n".join(lines)


def shipped_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name (`paper`, `reference`) or any YAML file by path."""
    path = Path(name_or_path)
    if not path.suffix and (SCENARIO_DIR / f"{name_or_path}.yaml").exists():
        path = SCENARIO_DIR / f"{name_or_path}.yaml"
    if not path.exists():
        raise ScenarioError(f"no scenario '{name_or_path}': not a file, and shipped ones are {shipped_scenarios()}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ScenarioError(f"invalid scenario {path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ScenarioError(f"invalid scenario {path}: the top level must be a mapping")
    sc = parse_scenario(data, str(path), base_dir=path.parent)
    check_network(sc, str(path))
    return sc


def with_overrides(sc: Scenario, overrides: dict[str, object]) -> Scenario:
    """`sc` with dotted keys set (`twin.sync_carries` -> "weights", `phases.1.vehicles` -> 80): the ablations and
    sensitivities of an experiment without a scenario file. ScenarioError (nothing changed) for a key the
    scenario does not have or a value it refuses."""
    data = sc.model_dump(mode="json")
    for key, value in overrides.items():
        node, parts = data, key.split(".")
        for depth, part in enumerate(parts):
            index = int(part) if isinstance(node, list) and part.isdigit() else part
            if (isinstance(node, dict) and index not in node) or (isinstance(node, list) and not (
                    isinstance(index, int) and index < len(node))):
                raise ScenarioError(f"--set {key}: the scenario has no {'.'.join(parts[:depth + 1])}")
            if depth == len(parts) - 1:
                node[index] = value
            else:
                node = node[index]
    source = f"{sc.name} with --set {', '.join(overrides)}"
    changed = parse_scenario(data, source)
    check_network(changed, source)
    return changed


def parse_scenario(data: dict, source: str = "<dict>", base_dir: Path | None = None) -> Scenario:
    """The scenario `data` describes (a relative network file is taken from `base_dir`, else the working
    directory), servers without coordinates placed by the network's rule. Whether the network exists and holds
    every server is `check_network`'s (load_scenario and with_overrides call it; a kept run's scenario is read
    without it)."""
    try:
        return Scenario.model_validate(_place_servers(data, source, base_dir), context={"base_dir": base_dir})
    except ValidationError as exc:
        raise ScenarioError(_format_error(exc, source)) from None


def _place_servers(data: dict, source: str, base_dir: Path | None) -> dict:
    """`data` with each server listed without x and y at its place by mobility.network.rsu_placement."""
    servers = data.get("servers")
    if not isinstance(servers, list):
        return data
    unplaced = [i for i, s in enumerate(servers) if isinstance(s, dict) and "x" not in s and "y" not in s]
    if not unplaced:
        return data
    try:
        mobility = MobilityConfig.model_validate(data.get("mobility", {}), context={"base_dir": base_dir})
    except ValidationError:
        return data  # the scenario's own validation names the field
    rule = mobility.network.rsu_placement
    if rule is None:
        return data  # servers.<i>.x: field required
    from twinloop.mobility import NetworkError, rsu_positions  # mobility imports this module

    info = _network_info(mobility.network, source)
    try:
        places = rsu_positions(rule, info, len(servers))
    except NetworkError as exc:
        raise ScenarioError(f"invalid scenario {source}:\n  mobility.network.rsu_placement: {exc}") from None
    placed = list(servers)
    for i in unplaced:
        placed[i] = {**servers[i], "x": places[i][0], "y": places[i][1]}
    return {**data, "servers": placed}


def check_network(sc: Scenario, source: str) -> None:
    """ScenarioError unless the network exists and has roads a car can drive on for ever (generates a netgenerate
    network, once: it is cached). A server may stand anywhere, off the roads too (its uplink falls with distance)."""
    _network_info(sc.mobility.network, source)


def _network_info(network: NetworkConfig, source: str) -> NetworkInfo:
    """The network's `twinloop.mobility.NetworkInfo`; ScenarioError if it is missing or unusable."""
    from twinloop.mobility import NetworkError, network_info, network_path  # mobility imports this module

    try:
        return network_info(network_path(network))
    except NetworkError as exc:
        raise ScenarioError(f"invalid scenario {source}:\n  mobility.network: {exc}") from None
