"""The policies that do not learn: Random (the paper's baseline) and four that bound the problem.

Each decides per vehicle from that vehicle's tick-start observation alone, so a decision never depends on which
host holds the vehicle or who decides beside it (both engines give the same actions, task by task):

* `local-only`: always the vehicle's own CPU;
* `nearest-rsu`: always offload, to the RSU with the best uplink (the nearest one: the rate falls with distance);
* `least-loaded`: always offload, to the RSU whose observed backlog would clear first (load / rate);
* `greedy-oracle`: the action with the least eq.-5 latency given the true tick-start state (every RSU's backlog
  and rate, the channel, the vehicle's own queue), local included: the full-information myopic choice. In this
  model the observation is that true state (twinloop.tick), so what the oracle has over a learner is the latency
  model itself; what it cannot see is the other vehicles' offloads of the same tick (decided at once), which is
  why a realised latency can exceed its estimate.

Ties go to the lowest action number. None of them draws from its random stream except Random.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from twinloop import physics
from twinloop.observation import Observations, server_load_feature
from twinloop.policies import PerVehicle

if TYPE_CHECKING:
    from twinloop.scenario import Scenario


class Random(PerVehicle):
    """Registered as `random`: local with probability p (the scenario's random_policy), else a uniformly random
    RSU, from each vehicle's own stream."""

    def __init__(self, sc: Scenario, capacity: int = 0, in_twin: bool = False):
        super().__init__(sc, capacity, in_twin)
        self.p_local = sc.random_policy.local_probability

    def act(self, slots: np.ndarray, obs: Observations) -> np.ndarray:
        out = np.empty(len(slots), dtype=np.int64)
        for k, slot in enumerate(slots):
            rng = self.rngs[slot]
            out[k] = 0 if rng.random() < self.p_local else 1 + int(rng.integers(self.n_actions - 1))
        return out


class LocalOnly(PerVehicle):
    """Registered as `local-only`."""

    def act(self, slots: np.ndarray, obs: Observations) -> np.ndarray:
        return np.zeros(len(slots), dtype=np.int64)


class NearestRsu(PerVehicle):
    """Registered as `nearest-rsu`."""

    def act(self, slots: np.ndarray, obs: Observations) -> np.ndarray:
        uplink = obs.states[:, 6::3]  # per server: the normalised uplink rate (twinloop.observation.build_states)
        return 1 + np.argmax(uplink, axis=1).astype(np.int64)


class LeastLoaded(PerVehicle):
    """Registered as `least-loaded`: from the observation only (its normalised backlog and rate features)."""

    def act(self, slots: np.ndarray, obs: Observations) -> np.ndarray:
        cfg = self.sc.agent
        load_at = 4 + server_load_feature(cfg)
        rate_at = 4 + (1 - server_load_feature(cfg))
        load = obs.states[:, load_at::3].astype(np.float64) * cfg.norm_load_cycles
        rate = obs.states[:, rate_at::3].astype(np.float64) * cfg.norm_server_rate_hz
        return 1 + np.argmin(load / rate, axis=1).astype(np.int64)


class GreedyOracle(PerVehicle):
    """Registered as `greedy-oracle`."""

    def act(self, slots: np.ndarray, obs: Observations) -> np.ndarray:
        return np.argmin(expected_latency(obs), axis=1).astype(np.int64)


def expected_latency(obs: Observations) -> np.ndarray:
    """Eq. 5 for every action of every deciding vehicle, [n, 1 + N] s, from the raw tick-start values: the very
    formulas the physical side then charges (twinloop.physics)."""
    if obs.uplink_bps is None:
        raise ValueError("expected_latency needs the raw observations (Observations.uplink_bps and the rest)")
    local = physics.computation_delay(obs.local_load_cycles, obs.demand_cycles, obs.local_rate_hz)
    compute = physics.computation_delay(obs.server_load_cycles[None, :], obs.demand_cycles[:, None],
                                        obs.server_rate_hz[None, :])
    offload = physics.transmission_delay(obs.data_bits[:, None], obs.uplink_bps) + compute
    return np.column_stack([local, offload])
