"""The one implementation of the paper's physics (eqs. 1-5): channel, transmission, computation, latency.

Everything is a pure function over numpy arrays so the physical side and the twin share it exactly.
Backlogs are fluid: a queue of L cycles at rate f drains by f * dt per elapsed dt, and a task of D
cycles accepted now finishes after (L + D) / f. Latency is the decision-time estimate of eq. 5
(docs/model.md, "Physics"): it is both the metric and the (negated) reward. `enqueue` is the one queue rule:
every queue in the system (a vehicle's CPU, an RSU, the PT's mirror of both) accepts a task through it.
"""

from __future__ import annotations

import numpy as np

from twinloop.scenario import ChannelConfig


def dbm_to_watt(dbm: float) -> float:
    return 10.0 ** ((dbm - 30.0) / 10.0)


def uplink_rate(distance_m: np.ndarray, ch: ChannelConfig) -> np.ndarray:
    """Eq. 1: r = B log2(1 + P d^-alpha / sigma^2), d clamped to the reference distance. bits/s."""
    d = np.maximum(np.asarray(distance_m, dtype=np.float64), ch.reference_distance_m)
    snr = dbm_to_watt(ch.tx_power_dbm) * d ** (-ch.path_loss_exponent) / ch.noise_power_w
    return ch.bandwidth_hz * np.log2(1.0 + snr)


def distances(vehicle_xy: np.ndarray, server_xy: np.ndarray) -> np.ndarray:
    """2-D Euclidean distances, [vehicles, servers]."""
    diff = vehicle_xy[:, None, :] - server_xy[None, :, :]
    return np.sqrt((diff * diff).sum(axis=-1))


def rate_matrix(vehicle_xy: np.ndarray, server_xy: np.ndarray, ch: ChannelConfig) -> np.ndarray:
    """Uplink rate of every vehicle to every server, [vehicles, servers] bits/s."""
    return uplink_rate(distances(vehicle_xy, server_xy), ch)


def transmission_delay(data_bits: float | np.ndarray, rate_bps: float | np.ndarray) -> np.ndarray:
    """Eq. 2: b / r (infinite for a dead link)."""
    rate = np.asarray(rate_bps, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return np.where(rate > 0, np.asarray(data_bits, dtype=np.float64) / rate, np.inf)


def computation_delay(load_cycles: float | np.ndarray, demand_cycles: float, rate_hz: float | np.ndarray):
    """Eqs. 3-4: (L + D) / f, for a server or the vehicle itself."""
    return (load_cycles + demand_cycles) / rate_hz


def enqueue(load_cycles, rate_hz, demand_cycles):
    """A task of D cycles joins a fluid queue of L cycles at rate f: it finishes after (L + D) / f (eqs. 3-4)
    and the backlog becomes L + D. Returns (computation time, new backlog)."""
    return computation_delay(load_cycles, demand_cycles, rate_hz), load_cycles + demand_cycles


def drain(load_cycles: np.ndarray, rate_hz: np.ndarray, dt_s: float) -> np.ndarray:
    """Backlog after dt seconds of processing at the current rate (never negative)."""
    return np.maximum(0.0, load_cycles - rate_hz * dt_s)


def offload_latency(data_bits: float, uplink_bps: float, compute_s: float) -> float:
    """Eq. 5 for an offloaded task: upload time b / r_ij plus the server's computation time."""
    return float(transmission_delay(data_bits, uplink_bps) + compute_s)


def task_latency(
    action: int,
    demand_cycles: float,
    data_bits: float,
    local_load: float,
    local_rate: float,
    server_load: np.ndarray,
    server_rate: np.ndarray,
    uplink_bps: np.ndarray,
) -> float:
    """Eq. 5: local (L_i + D)/f_i for action 0, else b/r_ij + (L_j + D)/f_j for server j = action - 1."""
    if action == 0:
        return float(computation_delay(local_load, demand_cycles, local_rate))
    j = action - 1
    return offload_latency(data_bits, uplink_bps[j], computation_delay(server_load[j], demand_cycles, server_rate[j]))
