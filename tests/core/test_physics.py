"""Physics (eqs. 1-5) against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twinloop import physics
from twinloop.scenario import ChannelConfig

CH = ChannelConfig(tx_power_dbm=30.0, noise_power_w=1e-13, path_loss_exponent=4.0, bandwidth_hz=1e6,
                   reference_distance_m=1.0)


def _rate_by_hand(d: float, p_w: float = 1.0, alpha: float = 4.0, sigma2: float = 1e-13, b: float = 1e6) -> float:
    return b * math.log2(1.0 + p_w * d ** (-alpha) / sigma2)


def test_dbm_to_watt() -> None:
    assert physics.dbm_to_watt(30.0) == pytest.approx(1.0, rel=1e-12)
    assert physics.dbm_to_watt(0.0) == pytest.approx(1e-3, rel=1e-12)
    assert physics.dbm_to_watt(20.0) == pytest.approx(0.1, rel=1e-12)


def test_uplink_rate_at_100m() -> None:
    expected = 1e6 * math.log2(1.0 + 1e-8 / 1e-13)  # P d^-4 = 1 * 100^-4 = 1e-8
    assert expected == pytest.approx(16.6096e6, rel=1e-5)  # the hand value itself: ~16.61 Mbit/s
    got = float(physics.uplink_rate(np.array(100.0), CH))
    assert got == pytest.approx(expected, rel=1e-12)
    assert got == pytest.approx(_rate_by_hand(100.0), rel=1e-12)


def test_uplink_rate_other_parameters() -> None:
    ch = ChannelConfig(tx_power_dbm=20.0, noise_power_w=1e-12, path_loss_exponent=3.0, bandwidth_hz=2e6)
    expected = 2e6 * math.log2(1.0 + 0.1 * 250.0 ** (-3.0) / 1e-12)
    assert float(physics.uplink_rate(np.array(250.0), ch)) == pytest.approx(expected, rel=1e-12)


def test_uplink_rate_clamps_below_reference_distance() -> None:
    at_one = _rate_by_hand(1.0)
    got = physics.uplink_rate(np.array([0.0, 0.3, 0.999, 1.0]), CH)
    np.testing.assert_allclose(got, at_one, rtol=1e-12)
    ch = ChannelConfig(reference_distance_m=10.0)
    np.testing.assert_allclose(physics.uplink_rate(np.array([2.0, 10.0]), ch), _rate_by_hand(10.0), rtol=1e-12)
    assert float(physics.uplink_rate(np.array(20.0), ch)) == pytest.approx(_rate_by_hand(20.0), rel=1e-12)


def test_uplink_rate_decreases_with_distance() -> None:
    r = physics.uplink_rate(np.array([1.0, 10.0, 100.0, 1000.0]), CH)
    assert np.all(np.diff(r) < 0)


def test_rate_matrix_shape_and_values() -> None:
    vehicles = np.array([[0.0, 0.0], [300.0, 400.0], [100.0, 0.0]])
    servers = np.array([[0.0, 0.0], [300.0, 400.0]])
    m = physics.rate_matrix(vehicles, servers, CH)
    assert m.shape == (3, 2)
    # vehicle 1 to server 0 is 500 m (3-4-5), and the reverse pair has the same distance
    assert m[1, 0] == pytest.approx(_rate_by_hand(500.0), rel=1e-12)
    assert m[0, 1] == pytest.approx(m[1, 0], rel=1e-12)
    assert m[0, 0] == pytest.approx(_rate_by_hand(1.0), rel=1e-12)  # co-located: clamped to 1 m
    assert m[2, 0] == pytest.approx(_rate_by_hand(100.0), rel=1e-12)


def test_rate_matrix_symmetric_for_same_points() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 2000, size=(5, 2))
    m = physics.rate_matrix(pts, pts, CH)
    assert m.shape == (5, 5)
    np.testing.assert_allclose(m, m.T, rtol=1e-12)
    d = physics.distances(pts, pts)
    np.testing.assert_allclose(np.diag(d), 0.0)
    np.testing.assert_allclose(d[0, 1], np.hypot(*(pts[0] - pts[1])), rtol=1e-12)


def test_transmission_delay() -> None:
    assert float(physics.transmission_delay(8e6, 4e6)) == pytest.approx(2.0)
    assert np.isinf(physics.transmission_delay(1e6, 0.0))


def test_task_latency_local() -> None:
    # (L + D) / f = (2e9 + 3e9) / 1e9 = 5 s
    lat = physics.task_latency(0, demand_cycles=3e9, data_bits=1e6, local_load=2e9, local_rate=1e9,
                               server_load=np.array([1e9, 0.0]), server_rate=np.array([2e9, 3e9]),
                               uplink_bps=np.array([1e6, 2e6]))
    assert lat == pytest.approx(5.0, rel=1e-12)


def test_task_latency_offload() -> None:
    server_load = np.array([1e9, 0.5e9, 4e9])
    server_rate = np.array([2e9, 2.5e9, 3.5e9])
    uplink = np.array([1e6, 2e6, 4e6])
    # action 2 -> server 1: b / r + (L_1 + D) / f_1 = 8e6 / 2e6 + (0.5e9 + 2e9) / 2.5e9 = 4 + 1 = 5 s
    lat = physics.task_latency(2, demand_cycles=2e9, data_bits=8e6, local_load=0.0, local_rate=1e9,
                               server_load=server_load, server_rate=server_rate, uplink_bps=uplink)
    assert lat == pytest.approx(5.0, rel=1e-12)
    # action 3 -> server 2: 8e6 / 4e6 + (4e9 + 2e9) / 3.5e9 = 2 + 6/3.5
    lat3 = physics.task_latency(3, 2e9, 8e6, 0.0, 1e9, server_load, server_rate, uplink)
    assert lat3 == pytest.approx(2.0 + 6.0 / 3.5, rel=1e-12)
    # action 1 -> server 0: 8 + 1.5 = 9.5; the local backlog does not matter when offloading
    lat1 = physics.task_latency(1, 2e9, 8e6, 7e9, 1e9, server_load, server_rate, uplink)
    assert lat1 == pytest.approx(8.0 + 1.5, rel=1e-12)


def test_drain() -> None:
    load = np.array([5e9, 1e9, 0.0, 2e9])
    rate = np.array([1e9, 3e9, 2e9, 0.5e9])
    out = physics.drain(load, rate, 2.0)
    np.testing.assert_allclose(out, [3e9, 0.0, 0.0, 1e9])
    assert np.all(out >= 0)
    np.testing.assert_array_equal(load, [5e9, 1e9, 0.0, 2e9])  # input untouched
    # exact drain by rate * dt when the queue is long enough
    assert float(physics.drain(np.array([10.0]), np.array([3.0]), 0.5)[0]) == pytest.approx(8.5)
    # never negative, for any dt
    rng = np.random.default_rng(1)
    many = physics.drain(rng.uniform(0, 1e9, 100), rng.uniform(1e8, 4e9, 100), 0.5)
    assert np.all(many >= 0)
