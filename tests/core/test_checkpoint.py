"""Agent checkpoints (twinloop.checkpoint): exact pack/unpack, save/load, corrupt files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from twinloop.agent import AgentPool
from twinloop.checkpoint import FORMAT, load_agents, pack, save_agents, unpack

torch.set_num_threads(1)  # tiny matmuls; the machine is shared


def _assert_same(a, b) -> None:
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray)
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    else:
        assert type(a) is type(b) and a == b


def test_pack_unpack_round_trip_exact() -> None:
    rng = np.random.default_rng(0)
    obj = {
        "f32": rng.standard_normal(17).astype(np.float32),
        "f64": rng.standard_normal((3, 4)),
        "i64": np.arange(-5, 5, dtype=np.int64),
        "i32_3d": np.arange(24, dtype=np.int32).reshape(2, 3, 4),
        "u8": np.array([0, 255, 7], dtype=np.uint8),
        "bool": np.array([True, False, True]),
        "f16": np.array([1.5, -2.25], dtype=np.float16),
        "big_endian": np.arange(4, dtype=">f8"),
        "scalar_array": np.array(3.25),
        "empty": np.zeros((0, 5), dtype=np.float32),
        "non_contiguous": np.arange(20, dtype=np.float32).reshape(4, 5)[:, ::2],
        "special": np.array([np.inf, -np.inf, -0.0, 1e-310]),
        "nested": {"deeper": {"x": np.ones(2, dtype=np.float32), "n": 3, "s": "text", "none": None},
                   "list": [1, 2.5, "a", np.arange(3)]},
        "np_scalar": np.float32(0.5),
        7: "int key",
    }
    back = unpack(pack(obj))
    expected = {**obj, "np_scalar": 0.5}  # numpy scalars become plain Python numbers
    _assert_same(expected, back)
    assert np.isnan(unpack(pack(np.array([np.nan])))[0])
    assert back["f32"].flags.writeable  # a real array, not a read-only buffer view
    back["f32"][0] = 99.0


def test_pack_refuses_unknown_objects() -> None:
    with pytest.raises(TypeError):
        pack({"x": object()})


def test_save_load_agents_round_trip(tmp_path: Path) -> None:
    from twinloop.scenario import AgentConfig

    cfg = AgentConfig(hidden=16, head_hidden=8, buffer_size=40, batch_size=8, learning_starts=8)
    pool = AgentPool(cfg, 4, 3)
    rng = np.random.default_rng(0)
    for k in range(2):
        slot = pool.add(f"veh{k:04d}", k)
        for _ in range(20):
            s = rng.random(4).astype(np.float32)
            pool.store(slot, s, int(rng.integers(3)), -float(rng.random()), s)
        pool.learn(np.array([slot]))
    states = {vid: pool.export_state(vid) for vid in pool.slot_of}
    path = tmp_path / "sub" / "ckpt.msgpack"
    save_agents(path, states, {"seed": 3, "scenario": "x"})
    assert path.exists() and list(path.parent.iterdir()) == [path]  # no temp file left behind
    agents, meta = load_agents(path)
    assert meta == {"seed": 3, "scenario": "x"}
    _assert_same(states, agents)
    other = AgentPool(cfg, 4, 3)
    other.add("veh0001", 9, agents["veh0001"])  # loads as a valid agent state
    np.testing.assert_array_equal(other.online[0].numpy(), pool.online[pool.slot("veh0001")].numpy())


@pytest.mark.parametrize("kind", ["garbage", "truncated", "wrong_format", "not_a_map", "empty"])
def test_corrupt_checkpoint_raises(tmp_path: Path, kind: str) -> None:
    good = pack({"format": FORMAT, "meta": {}, "agents": {"v": {"w": np.ones(8, np.float32)}}})
    blob = {
        "garbage": b"\xc1\xc1 definitely not msgpack",
        "truncated": good[: len(good) // 2],
        "wrong_format": pack({"format": "something-else/9", "meta": {}, "agents": {}}),
        "not_a_map": pack([1, 2, 3]),
        "empty": b"",
    }[kind]
    path = tmp_path / "bad.msgpack"
    path.write_bytes(blob)
    with pytest.raises(ValueError):
        load_agents(path)


def test_pack_object_array_refused_or_round_trips() -> None:
    arr = np.array([1, "a"], dtype=object)
    try:
        blob = pack({"o": arr})
    except TypeError:
        return  # refusing to encode is fine
    assert list(unpack(blob)["o"]) == [1, "a"]
