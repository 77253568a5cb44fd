"""proto.codec: the versioned envelope, strict decoding, the weight blob, the per-key reject counter."""

from __future__ import annotations

import logging
import math

import hypothesis
import msgpack
import numpy as np
import pytest
import torch
from helpers import _envelope, _pack, _unpack
from hypothesis import strategies as st

from proto import (
    PROTO_VERSION,
    ProtoError,
    RejectCounter,
    codec,
    decode,
    decode_agent_blob,
    encode,
    encode_agent_blob,
    messages,
)
from proto.codec import OTHER, REJECT_KEYS_MAX, REJECT_REASONS_MAX, REJECT_SHAPES_MAX, _checksum
from proto.messages import (
    AGENT_MESSAGE_BYTES,
    FLEET_MESSAGE_BYTES,
    MESSAGE_BYTES,
    Assign,
    Clock,
    DecideRequest,
    Held,
    Hold,
    OffloadRequest,
    OffloadTask,
    Released,
    RsuRestore,
    RsuStatus,
    TaskIn,
    TaskMetric,
    TickMetrics,
    VehicleState,
)
from twinloop.agent import AgentPool, Layout
from twinloop.policies import AgentStateError
from twinloop.scenario import AgentConfig

torch.set_num_threads(1)

S_DIM, N_ACT = 52, 17


# ---- envelope -----------------------------------------------------------------------------------
ROUND_TRIP = [
    Clock(tick=3, t=1.5, phase=0, vehicles=20, hosts=2, late_decisions=1),
    RsuStatus(server=4, tick=10, rate_hz=3.5e9, load_cycles=1.25e9),
    RsuRestore(run_id="run-1", epoch=2, tick=9, rate_hz=2e9, load_cycles=1.0000000000000002e9),
    OffloadRequest(epoch=2, tick=7, tasks=[OffloadTask(vid="veh.0", task_id=1, demand_cycles=2e9),
                                  OffloadTask(vid="veh_1-x", task_id=2, demand_cycles=3e9)]),
    DecideRequest(tick=1, t=0.5, server_rate_hz=[2e9, 3.5e9], server_load_cycles=[0.0, 1e8],
                  tasks=[TaskIn(vid="v1", task_id=0, data_bits=1e6, demand_cycles=1e9, uplink_bps=[1e6, 0.0])],
                  temperature_override=0.1),
    Assign(run_id="r1", epoch=1, vid="v9", number=9, rate_hz=8e8, load_cycles=0.0, tick=4, agent_seed=123, agent_blob=b"\x00\x01\xff"),
    Released(vid="v9", rate_hz=8e8, load_cycles=1e8, agent_blob=None, stream=[2**64 - 1, 0, 5, 2**63 + 1, 1, 2**32 - 1]),
    TickMetrics(run_id="r1", tick=2, t=1.0, server_rate_hz=[2e9], vehicles=3, generated_total=6, tasks=[
        TaskMetric(sim_time=1.0, vehicle="v1", task_id=5, template=0, demand_cycles=1e9, data_bits=2e6, action=3,
                   latency_s=0.25, phase=0)]),
    VehicleState(vid="v1", number=1, x=-3.5, y=10.0, vx=0.0, vy=-1e-3, rate_hz=8e8, load_cycles=0.0),
]


@pytest.mark.parametrize("msg", ROUND_TRIP, ids=lambda m: type(m).__name__)
def test_round_trip(msg) -> None:
    blob = encode(msg)
    env = _unpack(blob)
    assert env["v"] == PROTO_VERSION and env["type"] == type(msg).__name__
    assert decode(blob, type(msg)) == msg


def test_bytes_fields_travel_as_bin() -> None:
    msg = Assign(run_id="r1", epoch=1, vid="v1", number=1, rate_hz=1e9, agent_seed=0, agent_blob=bytes(range(256)))
    assert decode(encode(msg), Assign).agent_blob == bytes(range(256))
    assert decode(encode(msg.model_copy(update={"agent_blob": None})), Assign).agent_blob is None


def _good_status_body() -> dict:
    return {"server": 0, "tick": 1, "rate_hz": 2e9, "load_cycles": 0.0}


@pytest.mark.parametrize("payload, match", [
    (b"\xc1", "not msgpack"),  # 0xc1 is never used by msgpack
    (b"\x93\x01", "not msgpack"),  # truncated array
    (b"", "not msgpack"),
    (msgpack.packb([1, 2, 3]), "envelope"),
    (msgpack.packb({"v": 1, "type": "RsuStatus"}), "envelope"),
    (msgpack.packb({"v": 1, "type": "RsuStatus", "body": {}, "extra": 1}), "envelope"),
    (_envelope(_good_status_body(), "RsuStatus", v=PROTO_VERSION + 1), f"protocol version {PROTO_VERSION + 1}"),
    (_envelope(_good_status_body(), "RsuStatus", v=PROTO_VERSION - 1), f"protocol version {PROTO_VERSION - 1}"),
    (_envelope(_good_status_body(), "Clock"), "message type 'Clock', expected 'RsuStatus'"),
    (_envelope([0, 1, 2e9, 0.0], "RsuStatus"), "body must be a map"),
    (_envelope("body", "RsuStatus"), "body must be a map"),
    (_envelope({**_good_status_body(), "spare": 1}, "RsuStatus"), r"RsuStatus\.spare: Extra inputs"),
    (_envelope({k: v for k, v in _good_status_body().items() if k != "rate_hz"}, "RsuStatus"),
     r"RsuStatus\.rate_hz: Field required"),
    (_envelope({**_good_status_body(), "load_cycles": -1.0}, "RsuStatus"), r"RsuStatus\.load_cycles"),
    (_envelope({**_good_status_body(), "rate_hz": 0.0}, "RsuStatus"), r"RsuStatus\.rate_hz"),
    (_envelope({**_good_status_body(), "rate_hz": math.inf}, "RsuStatus"), r"RsuStatus\.rate_hz"),
    (_envelope({**_good_status_body(), "load_cycles": math.nan}, "RsuStatus"), r"RsuStatus\.load_cycles"),
    (_envelope({**_good_status_body(), "tick": -1}, "RsuStatus"), r"RsuStatus\.tick"),
])
def test_decode_rejects(payload: bytes, match: str) -> None:
    with pytest.raises(ProtoError, match=match):
        decode(payload, RsuStatus)


def test_error_message_counts_errors() -> None:
    with pytest.raises(ProtoError, match=r"\(3 error\(s\)\)"):
        decode(_envelope({"server": -1, "tick": -1, "rate_hz": -1.0, "load_cycles": 0.0}, "RsuStatus"), RsuStatus)


def test_a_payload_over_its_types_size_is_refused_before_it_is_unpacked(monkeypatch) -> None:
    """A small message's key takes at most MESSAGE_BYTES, a fleet-sized one FLEET_MESSAGE_BYTES: an oversized
    payload (here an array that would unpack to many times its size) is refused without unpacking it."""
    expanding = _envelope([0] * (MESSAGE_BYTES + 1), "RsuStatus")  # each 1-byte 0 unpacks to a Python int
    unpacked = []
    monkeypatch.setattr(msgpack, "unpackb", lambda *a, **k: unpacked.append(1))
    with pytest.raises(ProtoError, match=rf"RsuStatus: {len(expanding)} bytes, more than its {MESSAGE_BYTES}"):
        decode(expanding, RsuStatus)
    with pytest.raises(ProtoError, match=rf"more than its {FLEET_MESSAGE_BYTES}"):
        decode(b"\x00" * (FLEET_MESSAGE_BYTES + 1), TickMetrics)
    assert not unpacked
    monkeypatch.undo()
    assert Assign.max_bytes == AGENT_MESSAGE_BYTES > FLEET_MESSAGE_BYTES == TickMetrics.max_bytes > MESSAGE_BYTES
    status = RsuStatus(server=1, tick=2, rate_hz=1e9, load_cycles=0.0)
    assert decode(encode(status), RsuStatus) == status  # at its limit's side: decoded as before


def test_an_agent_blob_over_its_size_is_refused_before_it_is_unpacked(monkeypatch) -> None:
    monkeypatch.setattr(codec, "AGENT_BLOB_BYTES", 1000)
    with pytest.raises(ProtoError, match="AgentBlob: 1001 bytes, more than its 1000"):
        decode_agent_blob(b"\x00" * 1001, None)


def test_wrong_type_is_rejected_even_when_fields_fit() -> None:
    held = encode(Held(run_id="r1", tick=1, t=0.5, holds=[Hold(kind="start", hold_id="pt.start0")]))
    with pytest.raises(ProtoError, match="message type 'Held'"):
        decode(held, Clock)




# ---- weight blob --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pool() -> AgentPool:
    cfg = AgentConfig()
    p = AgentPool(cfg, S_DIM, N_ACT, capacity=4)
    p.add("v1", seed=11)
    slot = p.slot("v1")
    rng = np.random.default_rng(0)
    n = cfg.learning_starts + 5
    for _ in range(n):
        s = rng.random(S_DIM).astype(np.float32)
        p.store(slot, s, int(rng.integers(N_ACT)), -float(rng.random()), s + 0.01)
    p.learn(np.array([slot]))  # so the Adam moments and step are non-trivial
    return p


@pytest.fixture(scope="module")
def layout(pool: AgentPool) -> Layout:
    return pool.layout


def _assert_states_equal(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        if isinstance(a[k], np.ndarray):
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            assert np.array_equal(a[k], b[k]), k
        elif isinstance(a[k], dict):
            assert set(a[k]) == set(b[k])
            for kk in a[k]:
                assert a[k][kk].dtype == b[k][kk].dtype, (k, kk)
                assert np.array_equal(a[k][kk], b[k][kk]), (k, kk)
        else:
            assert type(a[k]) is type(b[k]) and a[k] == b[k], k


def test_agent_blob_round_trip_is_exact(pool: AgentPool, layout: Layout) -> None:
    state = pool.export_state("v1")
    assert state["updates"] == 1 and state["adam_step"] == 1 and len(state["replay"]["a"]) == 37
    blob = encode_agent_blob("v1", 7, state)
    agent, version, got = decode_agent_blob(blob, layout.signature)
    assert (agent, version) == ("v1", 7)
    _assert_states_equal(state, got)
    pool.validate_state(got)  # the decoded state is importable as it stands


def test_agent_blob_names_each_part_of_the_state_by_its_path(pool: AgentPool, layout: Layout) -> None:
    body = _unpack(encode_agent_blob("v1", 0, pool.export_state("v1")))["body"]
    assert set(body) == {"agent", "version", "arch", "tensors", "scalars", "checksum"}
    assert body["arch"] == layout.signature == "d3qn-silu-ln:52-256-64-17"
    assert set(body["tensors"]) == {"online", "target", "adam_m", "adam_v", "replay/s", "replay/a", "replay/r",
                                    "replay/s2"}
    assert body["tensors"]["online"]["shape"] == [layout.size] and body["tensors"]["online"]["dtype"] == "<f4"
    assert body["tensors"]["replay/s"]["shape"] == [37, S_DIM]
    assert set(body["scalars"]) == {"temperature", "updates", "adam_step", "replay_ptr"}
    assert len(body["checksum"]) == 16  # BLAKE2b-128


def test_any_policys_state_round_trips_through_the_blob() -> None:
    state = {"arch": "linear-q:4-3", "w": np.arange(12, dtype=np.float64).reshape(4, 3), "steps": 5, "lr": 0.5,
             "opt": {"m": np.zeros(3, np.float32), "kind": "sgd", "inner": {"n": np.ones(2, np.int32)}}}
    agent, version, got = decode_agent_blob(encode_agent_blob("v9", 2, state), "linear-q:4-3")
    assert (agent, version) == ("v9", 2)
    np.testing.assert_array_equal(got["w"], state["w"])
    assert got["w"].dtype == np.float64 and got["steps"] == 5 and got["lr"] == 0.5
    assert got["opt"]["kind"] == "sgd" and got["opt"]["inner"]["n"].dtype == np.int32


@pytest.mark.parametrize("state, match", [
    ({"arch": "x", "a/b": np.zeros(1)}, "is not a name"),
    ({"arch": "x", "a": object()}, "not an array, number or string"),
    ({"arch": "x", "a": [1, 2]}, "not an array, number or string"),
])
def test_a_state_the_blob_cannot_name_is_refused_when_encoded(state: dict, match: str) -> None:
    with pytest.raises(ProtoError, match=match):
        encode_agent_blob("v1", 0, state)


@pytest.mark.parametrize("mutate, match", [
    (lambda b: b["scalars"].update({"a/b/c/d/e": 1}), "at most 4 names"),
    (lambda b: b["scalars"].update({"online": 1}), "both a tensor and a scalar"),
    (lambda b: b["scalars"].update({"online/x": 1}), "goes through a value"),
    (lambda b: b["scalars"].update({"arch": "other"}), "given twice"),
    (lambda b: b["scalars"].update({"bad name": 1}), "is not a path"),
    (lambda b: b["scalars"].update({"t": [1]}), "is not a number or string"),
    (lambda b: b["scalars"].update({f"s{i}": i for i in range(70)}), "more than 64"),
])
def test_a_blob_whose_paths_do_not_make_a_state_is_refused(pool: AgentPool, layout: Layout, mutate,
                                                           match: str) -> None:
    env = _blob_env(pool, layout, optimizer=False, replay=False)
    mutate(env["body"])
    with pytest.raises(ProtoError, match=match):
        decode_agent_blob(_pack(env), layout.signature)


def test_weights_only_blob(pool: AgentPool, layout: Layout) -> None:
    state = pool.export_state("v1", optimizer=False, replay=False)
    agent, _, got = decode_agent_blob(encode_agent_blob("v1", 0, state), layout.signature)
    assert agent == "v1"
    assert not {"adam_m", "adam_v", "adam_step", "replay", "replay_ptr"} & set(got)
    _assert_states_equal(state, got)
    pool.validate_state(got)


def _blob_env(pool: AgentPool, layout: Layout, **export) -> dict:
    return _unpack(encode_agent_blob("v1", 0, pool.export_state("v1", **export)))


def test_checksum_mismatch_rejected(pool: AgentPool, layout: Layout) -> None:
    env = _blob_env(pool, layout)
    t = env["body"]["tensors"]["online"]
    data = bytearray(t["data"])
    data[len(data) // 2] ^= 0x01
    t["data"] = bytes(data)
    with pytest.raises(ProtoError, match="checksum mismatch"):
        decode_agent_blob(_pack(env), layout.signature)


def test_checksum_covers_names_dtypes_and_shapes(pool: AgentPool, layout: Layout) -> None:
    tensors = _blob_env(pool, layout, optimizer=False, replay=False)["body"]["tensors"]
    base = _checksum(tensors)
    t = tensors["online"]
    for change in ({"shape": [1, 256]}, {"dtype": "<i4"}):
        assert _checksum({**tensors, "online": {**t, **change}}) != base
    renamed = {k.replace("online", "online.c"): v for k, v in tensors.items()}
    assert _checksum(renamed) != base
    assert _checksum(dict(reversed(list(tensors.items())))) == base  # sorted order: map order does not matter


def test_wrong_arch_rejected(pool: AgentPool, layout: Layout) -> None:
    blob = encode_agent_blob("v1", 0, pool.export_state("v1", optimizer=False, replay=False))
    with pytest.raises(ProtoError, match="architecture"):
        decode_agent_blob(blob, Layout(S_DIM, N_ACT, 128, 64).signature)
    env = _unpack(blob)
    env["body"]["arch"] = "d3qn-silu-ln:52-256-64-18"
    with pytest.raises(ProtoError, match="architecture 'd3qn-silu-ln:52-256-64-18'"):
        decode_agent_blob(_pack(env), layout.signature)


@pytest.mark.parametrize("drop, match", [
    (["adam_m"], "adam_m"),
    (["online"], "online"),
    (["target"], "target"),
    (["replay/s2"], "replay.s2"),
])
def test_a_blob_missing_a_part_decodes_and_its_policy_refuses_the_state(pool: AgentPool, layout: Layout,
                                                                        drop: list[str], match: str) -> None:
    env = _blob_env(pool, layout)
    tensors = env["body"]["tensors"]
    for name in drop:
        del tensors[name]
    env["body"]["checksum"] = _checksum(tensors)  # a consistent checksum: the set itself is what is wrong
    _, _, state = decode_agent_blob(_pack(env), layout.signature)
    with pytest.raises(AgentStateError, match=match):
        pool.validate_state(state)


@pytest.mark.parametrize("dtype", ["|O", "<c8", "|b1", "<U4"])
def test_unsupported_dtype_rejected(pool: AgentPool, layout: Layout, dtype: str) -> None:
    env = _blob_env(pool, layout, optimizer=False, replay=False)
    tensors = env["body"]["tensors"]
    tensors["online"]["dtype"] = dtype
    env["body"]["checksum"] = _checksum(tensors)
    with pytest.raises(ProtoError, match="online has dtype"):
        decode_agent_blob(_pack(env), layout.signature)


def test_bad_tensor_bytes_rejected(pool: AgentPool, layout: Layout) -> None:
    env = _blob_env(pool, layout, optimizer=False, replay=False)
    tensors = env["body"]["tensors"]
    tensors["online"]["data"] = tensors["online"]["data"][:-4]  # one float short of its shape
    env["body"]["checksum"] = _checksum(tensors)
    with pytest.raises(ProtoError, match="bad tensor"):
        decode_agent_blob(_pack(env), layout.signature)


@pytest.mark.parametrize("mutate, match", [
    (lambda b: b.pop("checksum"), "missing or bad field"),
    (lambda b: b.pop("scalars"), "missing or bad field"),
    (lambda b: b.update(version="x"), "missing or bad field"),
    (lambda b: b.update(tensors=[1, 2]), "tensors and scalars must be maps"),
])
def test_malformed_blob_body_rejected(pool: AgentPool, layout: Layout, mutate, match: str) -> None:
    env = _blob_env(pool, layout, optimizer=False, replay=False)
    mutate(env["body"])
    with pytest.raises(ProtoError, match=match):
        decode_agent_blob(_pack(env), layout.signature)


def test_blob_envelope_rules_apply(pool: AgentPool, layout: Layout) -> None:
    env = _blob_env(pool, layout, optimizer=False, replay=False)
    with pytest.raises(ProtoError, match="protocol version"):
        decode_agent_blob(_pack({**env, "v": PROTO_VERSION + 1}), layout.signature)
    with pytest.raises(ProtoError, match="message type"):
        decode_agent_blob(_pack({**env, "type": "Ack"}), layout.signature)
    with pytest.raises(ProtoError, match="not msgpack"):
        decode_agent_blob(b"\xc1garbage", layout.signature)




# ---- reject counter -----------------------------------------------------------------------------
def test_reject_counter_counts_per_key(caplog: pytest.LogCaptureFixture) -> None:
    rc = RejectCounter("host:h1")
    with caplog.at_level(logging.WARNING, logger="twinloop.proto"):
        rc.reject("twinloop/d/host/h1/decide", "DecideRequest.tick: bad")
        rc.reject("twinloop/d/host/h1/decide", "again")
        rc.reject("twinloop/d/agent/v1/state", "checksum mismatch")
    assert rc.counts == {"twinloop/d/host/h1/decide": 2, "twinloop/d/agent/v1/state": 1}
    assert rc.total() == 3
    assert len(caplog.records) == 3
    last = caplog.records[-1].getMessage()
    assert "host:h1" in last and "twinloop/d/agent/v1/state" in last and "checksum mismatch" in last
    assert "(2 so far)" in caplog.records[1].getMessage()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="twinloop.proto"):
        for _ in range(30):  # a flood on one key: its 4th, 8th, 16th and 32nd are logged
            rc.reject("twinloop/d/host/h1/decide", "flood")
    assert [r.getMessage().split("(")[1].split(" ")[0] for r in caplog.records] == ["4", "8", "16", "32"]
    assert rc.counts["twinloop/d/host/h1/decide"] == 32


def test_reject_counter_counts_invented_keys_past_its_cap_by_shape_then_under_other() -> None:
    """~65,000 claim-token keys (a host-role insider) once made every ControlReply and Done too large to decode."""
    rc = RejectCounter("pt")
    for i in range(65_000):
        rc.reject(f"twinloop/d/claim/host/h{i}/z", f"Claim{i % 500}: not ours")
    rc.reject("twinloop/d/claim/host/h0/z", "again")  # a key counted by name stays counted by name
    claims = "twinloop/d/claim/host/*/*"
    assert len(rc.counts) == REJECT_KEYS_MAX + 1 and len(rc.reasons()) <= REJECT_REASONS_MAX + 1
    assert rc.counts["twinloop/d/claim/host/h0/z"] == 2 and rc.counts[claims] == 65_000 - REJECT_KEYS_MAX
    assert rc.total() == 65_001 and sum(rc.reasons().values()) == 65_001
    for i in range(REJECT_SHAPES_MAX + 5):  # invented shapes (a new last chunk each): capped too
        rc.reject(f"twinloop/d/host/h/verb{i}", "no such key")
    assert len(rc.counts) == REJECT_KEYS_MAX + REJECT_SHAPES_MAX + 1 and rc.counts[OTHER] == 6
    assert rc.total() == 65_001 + REJECT_SHAPES_MAX + 5


# ---- fuzzing: whatever arrives, decode answers a message or a ProtoError (a service counts it and lives on) ----
MESSAGE_TYPES = sorted((c for c in vars(messages).values() if isinstance(c, type) and issubclass(c, messages.Message)
                        and c is not messages.Message), key=lambda c: c.__name__)
_scalars = (st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
            | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20) | st.binary(max_size=20))
_values = st.recursive(_scalars, lambda inner: st.lists(inner, max_size=5)
                       | st.dictionaries(st.text(max_size=10), inner, max_size=5), max_leaves=20)


def _body_like(cls: type[messages.Message]) -> st.SearchStrategy[dict]:
    """Bodies with the message's own field names (so validation, not just the envelope, is reached) and any
    values, some fields missing, some extra."""
    names = list(cls.model_fields)
    return st.dictionaries(st.sampled_from(names) | st.text(max_size=8), _values, max_size=len(names) + 2)


@pytest.mark.slow  # ~2,000 payloads: `make test`, not the inner loop
@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
@hypothesis.settings(max_examples=60, deadline=None, derandomize=True)
@hypothesis.given(data=st.data())
def test_decode_of_anything_is_a_message_or_a_proto_error(cls, data) -> None:
    payload = data.draw(st.one_of(
        st.binary(max_size=200),  # not msgpack, or msgpack of anything
        _values.map(lambda v: msgpack.packb(v, use_bin_type=True)),
        st.builds(lambda v, t, body: msgpack.packb({"v": v, "type": t, "body": body}, use_bin_type=True),
                  st.sampled_from([PROTO_VERSION, PROTO_VERSION - 1, "4"]), st.sampled_from([cls.__name__, "Ack"]),
                  _body_like(cls)),
    ))
    try:
        msg = decode(payload, cls)
    except ProtoError:
        return
    assert isinstance(msg, cls) and decode(encode(msg), cls) == msg  # what is accepted is a valid message


@pytest.mark.slow
@hypothesis.settings(max_examples=60, deadline=None, derandomize=True)
@hypothesis.given(body=st.dictionaries(st.sampled_from(["agent", "version", "arch", "tensors", "scalars", "checksum"])
                                       | st.text(max_size=6), _values, max_size=8))
def test_decode_of_any_agent_blob_is_a_state_or_a_proto_error(layout: Layout, body: dict) -> None:
    payload = msgpack.packb({"v": PROTO_VERSION, "type": "AgentBlob", "body": body}, use_bin_type=True)
    with pytest.raises(ProtoError):
        decode_agent_blob(payload, layout.signature)  # no checksum over these tensors can match
