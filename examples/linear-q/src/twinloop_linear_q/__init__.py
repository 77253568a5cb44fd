"""Linear Q-learning, one learner per vehicle: a policy plug-in for TwinLoop, in numpy.

Q(s, a) = s . W[:, a] + b[a] on the eq.-7 observation; epsilon-greedy actions from the vehicle's own random stream
(greedy when the run sets a temperature: Exploit and Offline act on what they learned); one TD(0) step per
outcome, y = r * reward_scale + gamma * max_a' Q(s', a'), on the squared error clipped to +-td_clip. What TwinLoop
needs of it is `twinloop.policies.PerVehicle`'s protocol: the slots and streams come with the base class; this
class adds `act`, `store`/`learn`, and its state (W, b, epsilon, updates) as plain arrays and numbers, which
travel as TwinLoop's msgpack blobs through snapshots, twin syncs, backups, checkpoints and host moves.

Hyper-parameters: a scenario's `policies: {linear-q: {lr: ..., ...}}`, validated by `Params`.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from twinloop.observation import Observations
from twinloop.policies import AgentState, AgentStateError, PerVehicle, policy_params

NAME = "linear-q"


class Params(BaseModel):
    model_config = ConfigDict(extra="forbid")

    lr: float = Field(0.01, gt=0)
    gamma: float = Field(0.9, ge=0, lt=1)
    reward_scale: float = Field(0.1, gt=0, description="rewards are -latency in s: scaled before the TD target")
    td_clip: float = Field(10.0, gt=0)
    epsilon_start: float = Field(1.0, ge=0, le=1)
    epsilon_min: float = Field(0.02, ge=0, le=1)
    epsilon_decay: float = Field(0.995, gt=0, le=1, description="per TD step")


class LinearQ(PerVehicle):
    learns: ClassVar[bool] = True

    def __init__(self, sc, capacity: int = 0, in_twin: bool = False):
        super().__init__(sc, capacity, in_twin)
        self.params = policy_params(sc, NAME, Params)
        self.w: dict[int, np.ndarray] = {}  # slot -> W [S, A]
        self.b: dict[int, np.ndarray] = {}
        self.epsilon: dict[int, float] = {}
        self.updates: dict[int, int] = {}
        self.transitions: dict[int, tuple[np.ndarray, int, float, np.ndarray]] = {}  # stored, not yet learned

    @classmethod
    def signature(cls, sc) -> str:
        return f"{NAME}:{sc.state_dim}-{sc.n_actions}"

    # ---- state ------------------------------------------------------------------------------------------
    def added(self, slot: int, state: AgentState | None) -> None:
        if state is None:  # fresh: zero weights (every action equally good until it learns)
            state = {"w": np.zeros((self.sc.state_dim, self.n_actions)), "b": np.zeros(self.n_actions),
                     "epsilon": self.params.epsilon_start, "updates": 0}
        self.w[slot], self.b[slot] = state["w"].copy(), state["b"].copy()
        self.epsilon[slot], self.updates[slot] = float(state["epsilon"]), int(state["updates"])

    def export_state(self, agent_id: str) -> AgentState:
        i = self.slot_of[agent_id]
        return {"arch": self.signature(self.sc), "w": self.w[i].copy(), "b": self.b[i].copy(),
                "epsilon": self.epsilon[i], "updates": self.updates[i]}

    @classmethod
    def check_state(cls, sc, state: AgentState) -> None:
        if not isinstance(state, dict) or state.get("arch") != cls.signature(sc):
            raise AgentStateError(f"not a {cls.signature(sc)} state")
        for name, shape in (("w", (sc.state_dim, sc.n_actions)), ("b", (sc.n_actions,))):
            arr = state.get(name)
            if not isinstance(arr, np.ndarray) or arr.shape != shape or arr.dtype != np.float64:
                raise AgentStateError(f"{name}: expected float64 {shape}")
            if not np.isfinite(arr).all():
                raise AgentStateError(f"{name}: NaN or infinity")
        eps = state.get("epsilon")
        if not isinstance(eps, float) or not 0 <= eps <= 1:
            raise AgentStateError("epsilon must be a float in [0, 1]")
        if not isinstance(state.get("updates"), int) or state["updates"] < 0:
            raise AgentStateError("updates must be a non-negative integer")

    def apply_sync(self, agent_id: str, carried: AgentState) -> None:
        self.check_state(self.sc, carried)
        i = self.slot_of[agent_id]
        self.w[i], self.b[i], self.updates[i] = carried["w"].copy(), carried["b"].copy(), carried["updates"]

    @classmethod
    def explore_again(cls, sc, state: AgentState) -> AgentState:
        return {**state, "epsilon": policy_params(sc, NAME, Params).epsilon_start}

    # ---- acting and learning --------------------------------------------------------------------------
    def q(self, slot: int, s: np.ndarray) -> np.ndarray:
        return s.astype(np.float64) @ self.w[slot] + self.b[slot]

    def act(self, slots: np.ndarray, obs: Observations) -> np.ndarray:
        actions = np.empty(len(slots), dtype=np.int64)
        for k, slot in enumerate(slots):
            rng, greedy = self.rngs[slot], int(np.argmax(self.q(slot, obs.states[k])))
            explore = obs.temperature is None and rng.random() < self.epsilon[slot]
            actions[k] = int(rng.integers(self.n_actions)) if explore else greedy
        return actions

    def store(self, slot: int, s: np.ndarray, a: int, r: float, s2: np.ndarray) -> None:
        self.transitions[slot] = (s, a, r, s2)

    def learn(self, slots: np.ndarray) -> dict[str, np.ndarray]:
        p, errors = self.params, []
        for slot in slots:
            s, a, r, s2 = self.transitions.pop(int(slot))
            x = s.astype(np.float64)
            td = r * p.reward_scale + p.gamma * float(self.q(slot, s2).max()) - float(self.q(slot, s)[a])
            td = max(-p.td_clip, min(p.td_clip, td))
            self.w[slot][:, a] += p.lr * td * x
            self.b[slot][a] += p.lr * td
            self.epsilon[slot] = max(p.epsilon_min, self.epsilon[slot] * p.epsilon_decay)
            self.updates[slot] += 1
            errors.append(0.5 * td * td)
        return {"td_loss": np.array(errors), "epsilon": np.array([self.epsilon[int(s)] for s in slots])}

    def remove(self, agent_id: str) -> AgentState:
        slot = self.slot_of[agent_id]
        state = super().remove(agent_id)  # its state, exported before the slot is freed
        for table in (self.w, self.b, self.epsilon, self.updates, self.transitions):
            table.pop(slot, None)
        return state
