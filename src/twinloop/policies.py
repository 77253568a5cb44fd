"""What decides for the vehicles: the policy protocol, its registry, and the paper's D3QN as one entry of it.

A policy is a class registered under the entry-point group `twinloop.policies` (pyproject.toml): the core
registers `d3qn`, `random` and the baselines (twinloop.baselines) the same way a third-party package registers
its own (examples/linear-q). One instance holds the agents of one process (a vehicle host, the in-process engine,
the twin), one per vehicle, each with its own random stream and, when it learns, its own state.

The class answers, before any instance exists (torch-free, so the PT can ask it):

* `learns`: whether its agents learn online and so have a state (weights, optimiser, replay, ...);
* `signature(sc)`: the name of its state's schema for a scenario; every state and wire blob carries it, and
  a state of another signature is refused before anything is applied;
* `build(sc, capacity, in_twin)`: an instance with room for `capacity` agents (`in_twin`: the twin's copy);
* `check_state(sc, state)`: AgentStateError unless `state` would apply whole (the PT checks a backup with it
  before keeping it; the hosts and the twin check what they receive before applying it);
* `sync_content(state, carries)`: what a twin sync carries of a trained state ("weights" or "full");
* `explore_again(sc, state)`: a state set back to explore from the start (the twin's agents and the
  reference's Offline start so).

An instance does what the agent side of a tick needs (`Policy`): act on a batch of observations, store a
transition, learn, and export / import / validate its state as plain arrays and scalars (what travels as a
msgpack blob through snapshots, syncs, backups, checkpoints and host moves), plus each agent's random stream.
`PerVehicle` carries the bookkeeping every policy shares (slots and streams); a policy adds `act`, and a learning
one its state.
"""

from __future__ import annotations

import math
from importlib.metadata import EntryPoint, entry_points
from typing import TYPE_CHECKING, ClassVar, Protocol, TypeVar

import numpy as np
from pydantic import BaseModel, ValidationError

from twinloop.errors import InputError
from twinloop.layout import Layout
from twinloop.observation import Observations
from twinloop.world import AgentState, Stream, StreamError, export_stream, stream_from

if TYPE_CHECKING:
    from twinloop.scenario import AgentConfig, Scenario

M = TypeVar("M", bound=BaseModel)

POLICIES = "twinloop.policies"
DEFAULT_POLICY = "d3qn"

class AgentStateError(InputError):
    """An agent state that does not fit this policy (wrong signature, shapes, dtypes or values)."""


class PolicyError(InputError):
    """A policy name nothing registered, or a registration that is not a policy class."""


class Policy(Protocol):
    """One process's agents of one policy, one per vehicle id (what `PolicyClass.build` returns)."""

    learns: bool
    slot_of: dict[str, int]

    def __contains__(self, agent_id: str) -> bool: ...
    def __len__(self) -> int: ...
    def slot(self, agent_id: str) -> int: ...
    def add(self, agent_id: str, seed: int, state: AgentState | None = None, stream: Stream | None = None) -> int:
        """A new agent: fresh from `seed`, or from `state` (validated first); its draws start from `seed` or
        continue from `stream`. Nothing changes when either is bad (AgentStateError)."""
    def remove(self, agent_id: str) -> AgentState | None: ...
    def export_stream(self, agent_id: str) -> Stream: ...
    def export_state(self, agent_id: str) -> AgentState | None: ...
    def validate_state(self, state: AgentState) -> None: ...
    def apply_sync(self, agent_id: str, carried: AgentState) -> None:
        """Apply what a twin sync carried (`sync_content`), all or nothing."""
    def act(self, slots: np.ndarray, obs: Observations) -> np.ndarray: ...
    def store(self, slot: int, s: np.ndarray, a: int, r: float, s2: np.ndarray) -> None: ...
    def learn(self, slots: np.ndarray) -> dict[str, np.ndarray]:
        """A learning step for `slots`; per statistic (the training curves: twinloop.curves), one value per agent
        that took a step."""


class PolicyClass(Protocol):
    """What is registered under `twinloop.policies`: a class answering these before any instance exists."""

    learns: ClassVar[bool]

    @classmethod
    def signature(cls, sc: Scenario) -> str: ...
    @classmethod
    def build(cls, sc: Scenario, capacity: int, in_twin: bool = False) -> Policy: ...
    @classmethod
    def check_state(cls, sc: Scenario, state: AgentState) -> None: ...
    @classmethod
    def sync_content(cls, state: AgentState, carries: str) -> AgentState: ...
    @classmethod
    def explore_again(cls, sc: Scenario, state: AgentState) -> AgentState: ...


def _registered() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=POLICIES)}


def policy_names() -> list[str]:
    return sorted(_registered())


def check_policy_name(name: str) -> str:
    """`name` when a policy is registered under it (without importing it); PolicyError otherwise."""
    if name not in (registered := _registered()):
        known = ", ".join(sorted(registered)) or "none (is the project installed? pip install -e .)"
        raise PolicyError(f"unknown policy {name!r}; registered policies: {known}")
    return name


def load_policy(name: str) -> PolicyClass:
    """The class registered as `name` (PolicyError: none is, or it does not answer as a policy class)."""
    entry = _registered()[check_policy_name(name)]
    try:
        cls = entry.load()
    except Exception as exc:  # a broken plug-in: say which and why, before any run starts
        raise PolicyError(f"policy {name!r} ({entry.value}) does not import: {exc!r}") from exc
    missing = [a for a in ("learns", "signature", "build", "check_state", "sync_content", "explore_again") if not hasattr(cls, a)]
    if missing:
        raise PolicyError(f"policy {name!r} ({entry.value}) lacks {', '.join(missing)}: subclass "
                          "twinloop.policies.PerVehicle or answer twinloop.policies.PolicyClass")
    return cls


class PerVehicle:
    """Base of a policy: one slot and one random stream per vehicle; subclasses add `act` (and, when they learn,
    a state). A non-learning policy has no state (None) and never stores or learns."""

    learns: ClassVar[bool] = False

    def __init__(self, sc: Scenario, capacity: int = 0, in_twin: bool = False):
        self.sc = sc
        self.n_actions = sc.n_actions
        self.slot_of: dict[str, int] = {}
        self.rngs: list[np.random.Generator | None] = []

    # ---- the class's answers --------------------------------------------------------------------
    @classmethod
    def signature(cls, sc: Scenario) -> str:
        return f"{cls.__module__}.{cls.__qualname__}:{sc.state_dim}-{sc.n_actions}"

    @classmethod
    def build(cls, sc: Scenario, capacity: int, in_twin: bool = False) -> Policy:
        return cls(sc, capacity, in_twin)

    @classmethod
    def check_state(cls, sc: Scenario, state: AgentState) -> None:
        raise AgentStateError(f"{cls.__name__} has no agent state")

    @classmethod
    def sync_content(cls, state: AgentState, carries: str) -> AgentState:
        return state

    @classmethod
    def explore_again(cls, sc: Scenario, state: AgentState) -> AgentState:
        return state

    # ---- agents ---------------------------------------------------------------------------------
    def __contains__(self, agent_id: str) -> bool:
        return agent_id in self.slot_of

    def __len__(self) -> int:
        return len(self.slot_of)

    def slot(self, agent_id: str) -> int:
        return self.slot_of[agent_id]

    def add(self, agent_id: str, seed: int, state: AgentState | None = None, stream: Stream | None = None) -> int:
        if agent_id in self.slot_of:
            raise KeyError(f"agent {agent_id} already exists")
        if state is not None:
            self.validate_state(state)
        rng = np.random.default_rng(seed) if stream is None else generator_of(stream)
        slot = self.rngs.index(None) if None in self.rngs else len(self.rngs)
        if slot == len(self.rngs):
            self.rngs.append(None)
        self.rngs[slot] = rng
        self.slot_of[agent_id] = slot
        self.added(slot, state)
        return slot

    def added(self, slot: int, state: AgentState | None) -> None:
        """A learning policy sets up `slot`'s state here (fresh, or `state`, already validated)."""

    def remove(self, agent_id: str) -> AgentState | None:
        state = self.export_state(agent_id)
        self.rngs[self.slot_of.pop(agent_id)] = None
        return state

    def export_stream(self, agent_id: str) -> Stream:
        return export_stream(self.rngs[self.slot_of[agent_id]])

    # ---- state: none unless the policy learns ------------------------------------------------------
    def export_state(self, agent_id: str) -> AgentState | None:
        return None

    def validate_state(self, state: AgentState) -> None:
        type(self).check_state(self.sc, state)

    def apply_sync(self, agent_id: str, carried: AgentState) -> None:
        raise AgentStateError(f"{type(self).__name__} has no agent state to sync")

    def store(self, slot: int, s: np.ndarray, a: int, r: float, s2: np.ndarray) -> None:
        raise TypeError(f"{type(self).__name__} does not learn")

    def learn(self, slots: np.ndarray) -> dict[str, np.ndarray]:
        raise TypeError(f"{type(self).__name__} does not learn")

    def act(self, slots: np.ndarray, obs: Observations) -> np.ndarray:
        raise NotImplementedError


def policy_params(sc: Scenario, name: str, model: type[M]) -> M:
    """A plug-in's hyper-parameters: the scenario's `policies.<name>` validated by the policy's own pydantic model
    (defaults where it says nothing); a bad one is a ScenarioError naming the field, before anything runs."""
    from twinloop.scenario import ScenarioError

    try:
        return model.model_validate(sc.policies.get(name, {}))
    except ValidationError as exc:
        fields = "; ".join(f"policies.{name}.{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise ScenarioError(f"scenario {sc.name}: {fields}") from None


def generator_of(words: Stream) -> np.random.Generator:
    """The generator `export_stream` described; AgentStateError (nothing built) for malformed words."""
    try:
        return stream_from(words)
    except StreamError as exc:
        raise AgentStateError(str(exc)) from None


# ---- the paper's agent ----------------------------------------------------------------------------------
OPTIMIZER_KEYS = ("adam_m", "adam_v", "adam_step")
REPLAY_KEYS = ("replay", "replay_ptr")

# The largest weight or Adam first moment an agent state may carry (Adam's second moment: its square). Trained
# agents stay many orders below it; a state from a faulty or hostile peer past it (1e30 overflows float32 in the
# first layer) is refused wherever states are received (hosts, backups, the twin), before anything is applied.
PARAMETER_LIMIT = 1e6


class D3QN:
    """Registered as `d3qn`: the paper's D3QN agents (twinloop.agent.AgentPool, which imports torch only when
    built, so the PT and the orchestrator can ask this class without it)."""

    learns: ClassVar[bool] = True

    @classmethod
    def signature(cls, sc: Scenario) -> str:
        return Layout.of(sc).signature

    @classmethod
    def build(cls, sc: Scenario, capacity: int, in_twin: bool = False) -> Policy:
        from twinloop.agent import AgentPool

        pool = AgentPool(sc.agent, sc.state_dim, sc.n_actions, capacity)
        if in_twin:  # the twin's agents cool faster: T_DT is short (docs/model.md, "The twin")
            pool.temperature_decay = sc.twin.temperature_decay
        return pool

    @classmethod
    def check_state(cls, sc: Scenario, state: AgentState) -> None:
        check_d3qn_state(sc.agent, Layout.of(sc), state)

    @classmethod
    def sync_content(cls, state: AgentState, carries: str) -> AgentState:
        """"weights": online, target and update count; "full": with the optimiser moments and the replay buffer.
        Never the temperature: each physical agent keeps its own."""
        if carries == "full":
            return state
        return {k: v for k, v in state.items() if k not in OPTIMIZER_KEYS + REPLAY_KEYS}

    @classmethod
    def explore_again(cls, sc: Scenario, state: AgentState) -> AgentState:
        return {**state, "temperature": sc.agent.temperature_start}


def check_d3qn_state(cfg: AgentConfig, layout: Layout, state: AgentState) -> None:
    """Raise AgentStateError unless `state` can be applied whole to a D3QN agent of this layout and config
    (numpy only: the PT checks a backup with it before keeping it, the hosts and the twin before applying)."""
    if not isinstance(state, dict):
        raise AgentStateError("agent state must be a mapping")
    if state.get("arch") != layout.signature:
        raise AgentStateError(f"architecture {state.get('arch')!r} != {layout.signature!r}")
    P, S = layout.size, layout.state_dim

    def check_array(name: str, arr, shape, dtype) -> None:
        if not isinstance(arr, np.ndarray) or arr.shape != shape or arr.dtype != dtype:
            got = (getattr(arr, "shape", None), getattr(arr, "dtype", type(arr).__name__))
            raise AgentStateError(f"{name}: expected {dtype} {shape}, got {got}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise AgentStateError(f"{name}: contains NaN or infinity")

    def check_bound(name: str, arr: np.ndarray, limit: float) -> None:
        if arr.size and float(np.abs(arr).max()) > limit:
            raise AgentStateError(f"{name}: a value of magnitude {float(np.abs(arr).max()):.3g}, past {limit:g}")

    for key in ("online", "target"):
        check_array(key, state.get(key), (P,), np.float32)
        check_bound(key, state[key], PARAMETER_LIMIT)
    if "adam_m" in state or "adam_v" in state or "adam_step" in state:
        check_array("adam_m", state.get("adam_m"), (P,), np.float32)
        check_array("adam_v", state.get("adam_v"), (P,), np.float32)
        if not isinstance(state.get("adam_step"), int) or state["adam_step"] < 0:
            raise AgentStateError("adam_step must be a non-negative integer")
        if (state["adam_v"] < 0).any():
            raise AgentStateError("adam_v must be non-negative")
        check_bound("adam_m", state["adam_m"], PARAMETER_LIMIT)
        check_bound("adam_v", state["adam_v"], PARAMETER_LIMIT**2)
    if "replay" in state:
        rep = state["replay"]
        if not isinstance(rep, dict):
            raise AgentStateError("replay must be a mapping")
        if not isinstance(rep.get("a"), np.ndarray) or rep["a"].ndim != 1:
            raise AgentStateError("replay.a must be a 1-D int64 array")
        n = len(rep["a"])
        if n > cfg.buffer_size:
            raise AgentStateError(f"replay holds {n} transitions, buffer_size is {cfg.buffer_size}")
        check_array("replay.s", rep.get("s"), (n, S), np.float32)
        check_array("replay.s2", rep.get("s2"), (n, S), np.float32)
        check_array("replay.a", rep.get("a"), (n,), np.int64)
        check_array("replay.r", rep.get("r"), (n,), np.float32)
        if n and (rep["a"].min() < 0 or rep["a"].max() >= layout.n_actions):
            raise AgentStateError("replay.a holds an action outside 0..n_actions-1")
        if "replay_ptr" in state:
            ptr, R = state["replay_ptr"], cfg.buffer_size
            if not isinstance(ptr, int) or not (0 <= ptr < R) or (n < R and ptr != n):
                raise AgentStateError(f"replay_ptr {ptr!r} does not fit {n} transitions in a buffer of {R}")
    t = state.get("temperature")
    if not isinstance(t, float) or not math.isfinite(t) or t <= 0:
        raise AgentStateError("temperature must be a positive finite float")
    if t > cfg.temperature_start:  # it only decays from there (or is set to temperature_min)
        raise AgentStateError(f"temperature {t:g} is above the scenario's temperature_start "
                              f"{cfg.temperature_start:g}")
    if not isinstance(state.get("updates"), int) or state["updates"] < 0:
        raise AgentStateError("updates must be a non-negative integer")
