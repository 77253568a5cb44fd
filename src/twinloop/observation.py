"""What a deciding vehicle observes (eq. 7), written once: the agents learn on it, the baselines read it, the
environment (twinloop.env) hands it out. Numpy only: no policy's code is needed to build it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twinloop.scenario import AgentConfig


@dataclass(frozen=True)
class Observations:
    """What the deciding vehicles of one batch observe at the tick's start: the eq.-7 observations (`states`,
    normalised as the learning agents see them) and the raw values they are built from (SI units), for policies
    that reason on the model (twinloop.baselines). Per vehicle [n]; per server [N]; per vehicle and server [n, N]."""

    states: np.ndarray  # float32 [n, 4 + 3N]
    temperature: np.ndarray | None = None  # float64 [n]: every agent acts at this temperature; None: its own
    local_rate_hz: np.ndarray | None = None
    local_load_cycles: np.ndarray | None = None
    data_bits: np.ndarray | None = None
    demand_cycles: np.ndarray | None = None
    server_load_cycles: np.ndarray | None = None  # [N]: the tick-start backlogs every vehicle of the tick sees
    server_rate_hz: np.ndarray | None = None  # [N]
    uplink_bps: np.ndarray | None = None  # [n, N]

    def __len__(self) -> int:
        return len(self.states)


def observe(cfg: AgentConfig, local_rate: np.ndarray, local_load: np.ndarray, data_bits: np.ndarray,
            demand_cycles: np.ndarray, server_load: np.ndarray, server_rate: np.ndarray, uplink_bps: np.ndarray,
            temperature: np.ndarray | None = None) -> Observations:
    """A batch's observations, normalised and raw."""
    states = build_states(cfg, local_rate, local_load, data_bits, demand_cycles, server_load, server_rate, uplink_bps)
    return Observations(states, temperature, local_rate, local_load, data_bits, demand_cycles, server_load,
                        server_rate, uplink_bps)


def build_states(
    cfg: AgentConfig,
    local_rate: np.ndarray,
    local_load: np.ndarray,
    data_bits: np.ndarray,
    demand_cycles: np.ndarray,
    server_load: np.ndarray,
    server_rate: np.ndarray,
    uplink_bps: np.ndarray,
) -> np.ndarray:
    """Eq. 7 observations for n deciding vehicles: [f_i, L_i, b, D] + per server a triple, each raw SI value
    divided by a fixed constant (docs/model.md, "State, action, reward"; no clipping). Shapes: vehicle arrays [n], server_load and
    server_rate [N] (shared) or [n, N], uplink [n, N]. Returns float32 [n, 4 + 3N]."""
    n, N = uplink_bps.shape
    out = np.empty((n, 4 + 3 * N), dtype=np.float32)
    out[:, 0] = local_rate / cfg.norm_local_rate_hz
    out[:, 1] = local_load / cfg.norm_load_cycles
    out[:, 2] = data_bits / cfg.norm_data_bits
    out[:, 3] = demand_cycles / cfg.norm_demand_cycles
    load = np.broadcast_to(server_load / cfg.norm_load_cycles, (n, N))
    rate = np.broadcast_to(server_rate / cfg.norm_server_rate_hz, (n, N))
    first, second = (load, rate) if cfg.server_feature_order == "load_rate_uplink" else (rate, load)
    out[:, 4::3] = first
    out[:, 5::3] = second
    out[:, 6::3] = uplink_bps / cfg.norm_uplink_bps
    return out


def observation_meaning(cfg: AgentConfig) -> dict[str, float | str]:
    """What decides the meaning of an observation's numbers (its normalisers and the per-server feature order):
    an agent trained on one scenario acts sensibly on another only where these agree."""
    return {name: value for name, value in cfg.model_dump().items()
            if name.startswith("norm_") or name == "server_feature_order"}


def server_load_feature(cfg: AgentConfig) -> int:
    """Offset (within a server's triple) of the backlog feature, used to build s' from s."""
    return 0 if cfg.server_feature_order == "load_rate_uplink" else 1


def next_observations(cfg: AgentConfig, states: np.ndarray, actions: np.ndarray, demand: np.ndarray) -> np.ndarray:
    """s' = s with each task's own cycles added to the queue it chose (local or server)."""
    out = states.copy()
    load_offset = 4 + server_load_feature(cfg)
    for i, a in enumerate(actions):
        col = 1 if a == 0 else load_offset + 3 * (int(a) - 1)
        out[i, col] += demand[i] / cfg.norm_load_cycles
    return out
