"""proto.messages: the schemas' field rules (finite and non-negative numbers, vehicle ids, random streams)."""

from __future__ import annotations

import math
from dataclasses import asdict

import pytest
from helpers import _envelope, _pack, _unpack

from proto import ProtoError, decode, encode
from proto.messages import (
    MAX_QUANTITY,
    Assign,
    FleetPositions,
    OffloadRequest,
    OutcomeRequest,
    TaskMetric,
    VehicleState,
)
from twinloop.records import TASK_FIELDS, task_record


def _vehicle_body(**kw) -> dict:
    body = {"vid": "v1", "number": 1, "x": 0.0, "y": 0.0, "vx": 0.0, "vy": 0.0, "rate_hz": 8e8, "load_cycles": 0.0}
    body.update(kw)
    return body


@pytest.mark.parametrize("field, value", [("x", math.nan), ("y", math.inf), ("vx", -math.inf)])
def test_nan_and_inf_rejected_in_finite_fields(field: str, value: float) -> None:
    with pytest.raises(ProtoError, match=rf"VehicleState\.{field}: .*finite"):
        decode(_envelope(_vehicle_body(**{field: value}), "VehicleState"), VehicleState)


def test_negative_load_rejected() -> None:
    with pytest.raises(ProtoError, match=r"VehicleState\.load_cycles: .*greater than or equal to 0"):
        decode(_envelope(_vehicle_body(load_cycles=-5.0), "VehicleState"), VehicleState)


@pytest.mark.parametrize("vid", ["a/b", "v*", "**", "", "v 1", "x" * 65, "$*"])
def test_bad_vehicle_id_rejected(vid: str) -> None:
    with pytest.raises(ProtoError, match=r"VehicleState\.vid"):
        decode(_envelope(_vehicle_body(vid=vid), "VehicleState"), VehicleState)
    body = {"epoch": 1, "tick": 0, "tasks": [{"vid": vid, "task_id": 0, "demand_cycles": 1e9}]}
    with pytest.raises(ProtoError, match=r"OffloadRequest\.tasks\.0\.vid"):
        decode(_envelope(body, "OffloadRequest"), OffloadRequest)


@pytest.mark.parametrize("stream", [[1, 2, 3, 4, 5], [1, 2, 3, 4, 5, 6, 7], [-1, 0, 0, 1, 0, 0], [1.5, 0, 0, 1, 0, 0],
                                    ["a", 0, 0, 1, 0, 0]])
def test_a_stream_is_six_uint64_words(stream) -> None:
    good = encode(Assign(run_id="r1", epoch=1, vid="v1", number=1, rate_hz=8e8, agent_seed=1, stream=[0, 0, 0, 1, 0, 0]))
    env = _unpack(good)
    env["body"]["stream"] = stream
    with pytest.raises(ProtoError, match="stream"):
        decode(_pack(env), Assign)


def test_values_that_would_overflow_an_agents_float32_state_or_its_seed_are_refused() -> None:
    """A latency of 1e308 passes "finite" but is -inf as a float32 reward; a rate of 1e19 Hz is no RSU's: both are
    refused before anything changes, and an agent seed must be a uint64."""
    outcome = {"tick": 3, "outcomes": [{"vid": "v1", "task_id": 1, "action": 0, "latency_s": 1e308}]}
    with pytest.raises(ProtoError, match=r"OutcomeRequest\.outcomes\.0\.latency_s"):
        decode(_envelope(outcome, "OutcomeRequest"), OutcomeRequest)
    outcome["outcomes"][0]["latency_s"] = MAX_QUANTITY
    assert decode(_envelope(outcome, "OutcomeRequest"), OutcomeRequest).outcomes[0].latency_s == MAX_QUANTITY
    with pytest.raises(ValueError, match="agent_seed"):  # msgpack cannot even carry it; the model says so too
        Assign(run_id="r", epoch=1, vid="v1", number=1, rate_hz=8e8, agent_seed=2**64)
    assign = {"run_id": "r", "epoch": 1, "vid": "v1", "number": 1, "rate_hz": 1e19, "agent_seed": 2**64 - 1}
    with pytest.raises(ProtoError, match=r"Assign\.rate_hz"):
        decode(_envelope(assign, "Assign"), Assign)


def test_fleet_positions_have_aligned_columns_of_finite_coordinates() -> None:
    good = FleetPositions(run_id="r1", tick=3, t=1.5, vehicles=["v1", "v2"], x=[0.0, 10.5], y=[-3.0, 7.25])
    assert decode(encode(good), FleetPositions) == good
    empty = FleetPositions(run_id="r1", tick=0, t=0.0, vehicles=[], x=[], y=[])  # before the first vehicle
    assert decode(encode(empty), FleetPositions) == empty
    body = good.model_dump()
    bad_columns = [({"x": [0.0]}, "2 vehicles with 1 x and 2 y"), ({"y": [1.0, 2.0, 3.0]}, "2 x and 3 y"),
                   ({"vehicles": ["v1"]}, "1 vehicles with 2 x")]
    non_finite = [({"x": [0.0, math.nan]}, r"\.x\.1: .*finite"),
                  ({"y": [math.inf, 0.0]}, r"\.y\.0: .*finite")]
    for bad, match in bad_columns + non_finite:
        with pytest.raises(ProtoError, match=rf"^FleetPositions.*{match}"):
            decode(_envelope(body | bad, "FleetPositions"), FleetPositions)
    with pytest.raises(ValueError, match="2 vehicles with 1 x"):  # the model refuses it before it is sent
        FleetPositions(run_id="r1", tick=3, t=1.5, vehicles=["v1", "v2"], x=[0.0], y=[0.0, 1.0])


def test_a_task_metric_is_the_task_records_wire_form_field_for_field() -> None:
    """TaskRecord declares a task's fields once; the wire form has exactly those, of the same types."""
    assert set(TaskMetric.model_fields) == set(TASK_FIELDS)  # DrawnTask's, then action and latency_s
    record = task_record({"sim_time": "1.5", "vehicle": "v1", "task_id": "3", "template": 2, "demand_cycles": 1e9,
                          "data_bits": 2e6, "action": "0", "latency_s": 0.25, "phase": 1})  # a CSV row's strings
    assert TaskMetric(**asdict(record)).model_dump() == asdict(record)
    assert [type(v) for v in asdict(record).values()] == list(TASK_FIELDS.values())
