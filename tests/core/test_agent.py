"""The batched D3QN agent pool: learning, batching equivalence, state export/import, Boltzmann, Adam."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from twinloop.agent import AgentPool, Layout, boltzmann_probabilities, forward
from twinloop.observation import Observations
from twinloop.policies import AgentStateError, generator_of
from twinloop.scenario import AgentConfig
from twinloop.world import export_stream

torch.set_num_threads(1)  # tiny matmuls; the machine is shared

S_DIM, N_ACT = 4, 3
SMALL = dict(hidden=32, head_hidden=16, buffer_size=200, batch_size=16, learning_starts=16, lr=3e-3)


def small_cfg(**kw) -> AgentConfig:
    return AgentConfig(**{**SMALL, **kw})


def bandit(rng: np.random.Generator, n: int):
    """Contextual bandit: reward 0 for action argmax(s[:3]), -1 otherwise."""
    s = rng.random((n, S_DIM)).astype(np.float32)
    a = rng.integers(N_ACT, size=n)
    r = np.where(a == s[:, :3].argmax(axis=1), 0.0, -1.0)
    return s, a, r


def fill(pool: AgentPool, slot: int, rng: np.random.Generator, n: int) -> None:
    s, a, r = bandit(rng, n)
    for i in range(n):
        pool.store(slot, s[i], int(a[i]), float(r[i]), s[i])


def full_state_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in ("online", "target", "adam_m", "adam_v"):
        assert a[key].dtype == b[key].dtype
        np.testing.assert_array_equal(a[key], b[key])
    for key in ("arch", "adam_step", "temperature", "updates"):
        assert a[key] == b[key]
    assert a["replay"].keys() == b["replay"].keys()
    for key in a["replay"]:
        assert a["replay"][key].dtype == b["replay"][key].dtype
        np.testing.assert_array_equal(a["replay"][key], b["replay"][key])


def trained_pool(seed: int = 0, steps: int = 20, **kw) -> tuple[AgentPool, int]:
    pool = AgentPool(small_cfg(**kw), S_DIM, N_ACT)
    slot = pool.add("v0", seed)
    rng = np.random.default_rng(seed + 1000)
    fill(pool, slot, rng, 40)
    for _ in range(steps):
        pool.learn(np.array([slot]))
    return pool, slot


# ---- (a) learning --------------------------------------------------------------------------------------------


def test_learns_contextual_bandit() -> None:
    pool = AgentPool(small_cfg(gamma=0.0), S_DIM, N_ACT)
    slot = pool.add("a", 3)
    rng = np.random.default_rng(103)
    test_states = rng.random((1000, S_DIM)).astype(np.float32)
    best = test_states[:, :3].argmax(axis=1)
    slots = np.full(len(test_states), slot)

    fill(pool, slot, rng, 16)
    for _ in range(1000):
        fill(pool, slot, rng, 4)  # fresh random transitions with their true rewards (s2 = s)
        pool.learn(np.array([slot]))
    assert pool.updates[slot] == 1000

    q = pool.q_values(slots, test_states)
    greedy = q.argmax(axis=1)
    assert (greedy == best).mean() > 0.9
    # Q approximates the reward: ~0 for the best action, ~-1 for the others
    q_best = q[np.arange(len(q)), best]
    q_other = (q.sum(axis=1) - q_best) / (N_ACT - 1)
    assert q_best.mean() > -0.35
    assert q_other.mean() < -0.65


def test_learn_waits_for_learning_starts() -> None:
    pool = AgentPool(small_cfg(), S_DIM, N_ACT)
    slot = pool.add("a", 0)
    fill(pool, slot, np.random.default_rng(0), 15)
    before = pool.online[slot].clone()
    assert pool.learn(np.array([slot])) == {}
    assert torch.equal(pool.online[slot], before)
    assert pool.updates[slot] == 0
    fill(pool, slot, np.random.default_rng(1), 1)
    stats = pool.learn(np.array([slot]))
    assert set(stats) == {"td_loss", "mean_q", "temperature", "replay_size"}
    assert all(v.shape == (1,) and np.isfinite(v).all() for v in stats.values())
    assert stats["replay_size"][0] == 16 and stats["temperature"][0] == pool.temperature[slot]
    assert not torch.equal(pool.online[slot], before)
    assert pool.updates[slot] == 1


# ---- (b) batched == one at a time ----------------------------------------------------------------------------


def test_batched_learning_equals_sequential() -> None:
    cfg = small_cfg(gamma=0.9)
    pools = [AgentPool(cfg, S_DIM, N_ACT) for _ in range(2)]
    for pool in pools:
        for k in range(2):
            slot = pool.add(f"v{k}", 10 + k)
            fill(pool, slot, np.random.default_rng(50 + k), 60)
    batched, single = pools
    np.testing.assert_array_equal(batched.online.numpy(), single.online.numpy())
    for _ in range(5):
        lb = batched.learn(np.array([0, 1]))["td_loss"]
        l0 = single.learn(np.array([0]))["td_loss"]
        l1 = single.learn(np.array([1]))["td_loss"]
        np.testing.assert_allclose(lb, np.concatenate([l0, l1]), rtol=1e-5, atol=1e-6)
    for name in ("online", "target", "adam_m", "adam_v", "adam_step"):
        np.testing.assert_allclose(getattr(batched, name)[:2].numpy(), getattr(single, name)[:2].numpy(),
                                   rtol=1e-5, atol=1e-5, err_msg=name)
    np.testing.assert_array_equal(batched.temperature[:2], single.temperature[:2])
    np.testing.assert_array_equal(batched.updates[:2], [5, 5])
    # the two agents really differ (independent)
    assert not torch.allclose(batched.online[0], batched.online[1])


def test_learning_one_agent_leaves_others_untouched() -> None:
    pool = AgentPool(small_cfg(), S_DIM, N_ACT)
    for k in range(3):
        fill(pool, pool.add(f"v{k}", k), np.random.default_rng(k), 30)
    before = pool.export_state("v1")
    pool.learn(np.array([0, 2]))
    full_state_equal(pool.export_state("v1"), before)


# ---- (c) export / import ----------------------------------------------------------------------------------


def test_export_import_round_trip_exact() -> None:
    src, slot = trained_pool(seed=1, steps=7)
    src.temperature[slot] = 0.4321
    state = src.export_state("v0")
    assert state["adam_step"] == 7 and state["updates"] == 7
    assert state["replay"]["a"].shape == (40,)

    dst = AgentPool(src.cfg, S_DIM, N_ACT)
    dst.add("other", 99)
    dst.import_state("other", state)
    full_state_equal(dst.export_state("other"), state)
    # also via add(state=...)
    dst.add("fresh", 5, state)
    full_state_equal(dst.export_state("fresh"), state)
    # the imported agent behaves identically: same Q-values
    x = np.random.default_rng(0).random((8, S_DIM)).astype(np.float32)
    np.testing.assert_array_equal(dst.q_values(np.full(8, dst.slot("fresh")), x), src.q_values(np.full(8, slot), x))
    # the export is a copy, not a view
    state["online"][:] = 0
    assert not np.all(src.online[slot].numpy() == 0)


def test_export_replay_chronological_after_wrap() -> None:
    pool = AgentPool(small_cfg(buffer_size=20, batch_size=4, learning_starts=4), S_DIM, N_ACT)
    slot = pool.add("v", 0)
    for i in range(27):
        s = np.full(S_DIM, i, dtype=np.float32)
        pool.store(slot, s, i % N_ACT, float(i), s + 1)
    rep = pool.export_state("v")["replay"]
    np.testing.assert_array_equal(rep["r"], np.arange(7, 27, dtype=np.float32))
    np.testing.assert_array_equal(rep["a"], np.arange(7, 27) % N_ACT)
    np.testing.assert_array_equal(rep["s"][:, 0], np.arange(7, 27))
    np.testing.assert_array_equal(rep["s2"][:, 0], np.arange(8, 28))
    # import then more stores keep chronological order
    other = AgentPool(pool.cfg, S_DIM, N_ACT)
    oslot = other.add("w", 1, pool.export_state("v"))
    other.store(oslot, np.zeros(S_DIM, np.float32), 0, 100.0, np.zeros(S_DIM, np.float32))
    r = other.export_state("w")["replay"]["r"]
    np.testing.assert_array_equal(r, np.r_[np.arange(8, 27), 100.0].astype(np.float32))


def test_a_sync_applies_what_it_carries_and_never_the_temperature() -> None:
    src, _ = trained_pool(seed=2, steps=5)
    state = src.export_state("v0")
    weights_only = {k: v for k, v in state.items() if k not in ("adam_m", "adam_v", "adam_step", "replay", "replay_ptr")}
    dst = AgentPool(src.cfg, S_DIM, N_ACT)
    dst.add("w", 7)
    before = dst.export_state("w")
    dst.apply_sync("w", weights_only)
    after = dst.export_state("w")
    np.testing.assert_array_equal(after["online"], state["online"])
    assert after["adam_step"] == 0 and len(after["replay"]["a"]) == 0 and after["temperature"] == before["temperature"]
    dst.apply_sync("w", state)
    full_state_equal(dst.export_state("w"), {**state, "temperature": before["temperature"]})


def test_import_parts_only() -> None:
    src, _ = trained_pool(seed=2, steps=5)
    state = src.export_state("v0")
    dst = AgentPool(src.cfg, S_DIM, N_ACT)
    dst.add("w", 7)
    before = dst.export_state("w")
    dst.import_state("w", state, {"weights"})
    after = dst.export_state("w")
    np.testing.assert_array_equal(after["online"], state["online"])
    np.testing.assert_array_equal(after["target"], state["target"])
    np.testing.assert_array_equal(after["adam_m"], before["adam_m"])
    assert after["adam_step"] == before["adam_step"] == 0
    assert len(after["replay"]["a"]) == 0
    assert after["temperature"] == before["temperature"]


def test_remove_returns_state_and_frees_slot() -> None:
    pool, slot = trained_pool(seed=0, steps=3)
    expected = pool.export_state("v0")
    final = pool.remove("v0")
    full_state_equal(final, expected)
    assert "v0" not in pool and len(pool) == 0
    assert pool.add("v1", 4) == slot  # slot reused
    assert pool.buf_size[slot] == 0 and pool.adam_step[slot] == 0 and pool.updates[slot] == 0
    with pytest.raises(KeyError):
        pool.add("v1", 4)


def test_pool_grows_beyond_capacity_preserving_agents() -> None:
    pool = AgentPool(small_cfg(), S_DIM, N_ACT, capacity=2)
    first = pool.add("a0", 0)
    fill(pool, first, np.random.default_rng(0), 20)
    saved = pool.export_state("a0")
    for k in range(1, 5):
        pool.add(f"a{k}", k)
    assert len(pool) == 5
    full_state_equal(pool.export_state("a0"), saved)


def test_cold_init_seeded_and_orthogonal() -> None:
    cfg = small_cfg()
    p1, p2 = AgentPool(cfg, S_DIM, N_ACT), AgentPool(cfg, S_DIM, N_ACT)
    p1.add("x", 42)
    p2.add("y", 42)
    p2.add("z", 43)
    np.testing.assert_array_equal(p1.online[0].numpy(), p2.online[0].numpy())
    np.testing.assert_array_equal(p1.online[0].numpy(), p1.target[0].numpy())
    assert not torch.equal(p2.online[0], p2.online[1])
    parts = p1.layout.split(p1.online[0].numpy())
    np.testing.assert_array_equal(parts["norm.w"], 1.0)
    for name, arr in parts.items():
        if name.endswith(".b") or name == "norm.b":
            np.testing.assert_array_equal(arr, 0.0)
    w = parts["trunk2.w"]  # square [h, h]: orthogonal * gain
    np.testing.assert_allclose(w.T @ w, 2.0 * np.eye(w.shape[0]), atol=1e-4)


# ---- (d) bad states ---------------------------------------------------------------------------------------


def _bad(state: dict, kind: str) -> dict:
    s = copy.deepcopy(state)
    if kind == "arch":
        s["arch"] = "d3qn-silu-ln:4-64-16-3"
    elif kind == "shape":
        s["online"] = s["online"][:-1].copy()
    elif kind == "nan":
        s["target"][5] = np.nan
    elif kind == "inf_adam":
        s["adam_m"][0] = np.inf
    elif kind == "dtype":
        s["online"] = s["online"].astype(np.float64)
    elif kind == "neg_temperature":
        s["temperature"] = -0.5
    elif kind == "int_temperature":
        s["temperature"] = 1
    elif kind == "replay_action":
        s["replay"]["a"][3] = N_ACT
    elif kind == "replay_negative_action":
        s["replay"]["a"][0] = -1
    elif kind == "replay_dtype":
        s["replay"]["r"] = s["replay"]["r"].astype(np.float64)
    elif kind == "replay_shape":
        s["replay"]["s2"] = s["replay"]["s2"][:-1].copy()
    elif kind == "negative_adam_v":
        s["adam_v"][0] = -1.0
    elif kind == "adam_step":
        s["adam_step"] = -3
    elif kind == "huge_weight":  # finite, but it overflows float32 in the first layer
        s["online"][5] = 1e30
    elif kind == "huge_target":
        s["target"][0] = -2e6
    elif kind == "huge_adam_m":
        s["adam_m"][1] = 1e7
    elif kind == "huge_adam_v":
        s["adam_v"][2] = 1e13
    elif kind == "huge_temperature":
        s["temperature"] = 1e300
    elif kind == "missing_target":
        del s["target"]
    elif kind == "not_dict":
        return [1, 2, 3]  # type: ignore[return-value]
    else:
        raise AssertionError(kind)
    return s


BAD_KINDS = ["arch", "shape", "nan", "inf_adam", "dtype", "neg_temperature", "replay_action",
             "replay_negative_action", "replay_dtype", "replay_shape", "negative_adam_v", "adam_step",
             "huge_weight", "huge_target", "huge_adam_m", "huge_adam_v", "huge_temperature", "missing_target",
             "not_dict"]


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_bad_state_rejected_atomically(kind: str) -> None:
    src, _ = trained_pool(seed=3, steps=4)
    good = src.export_state("v0")
    bad = _bad(good, kind)

    dst, _ = trained_pool(seed=8, steps=2)  # a different agent: its weights differ from `good`'s
    before = dst.export_state("v0")
    assert not np.array_equal(before["online"], good["online"])
    with pytest.raises(AgentStateError):
        dst.import_state("v0", bad)
    full_state_equal(dst.export_state("v0"), before)
    with pytest.raises(AgentStateError):
        dst.validate_state(bad)
    with pytest.raises(AgentStateError):
        dst.add("new", 1, bad)
    assert "new" not in dst and len(dst) == 1
    dst.validate_state(good)  # the unmodified state is fine


def test_oversized_replay_rejected() -> None:
    src, _ = trained_pool(seed=0, steps=0)
    state = src.export_state("v0")
    small = AgentPool(small_cfg(buffer_size=30, batch_size=16, learning_starts=16), S_DIM, N_ACT)
    small.add("v", 0)
    with pytest.raises(AgentStateError, match="buffer_size"):
        small.import_state("v", state)  # 40 transitions > 30


# ---- (e) temperature --------------------------------------------------------------------------------------


def test_temperature_decays_per_step_until_floor() -> None:
    cfg = small_cfg(temperature_start=1.0, temperature_min=0.5, temperature_decay=0.8)
    pool = AgentPool(cfg, S_DIM, N_ACT)
    slot = pool.add("v", 0)
    idle = pool.add("idle", 1)
    fill(pool, slot, np.random.default_rng(0), 20)
    expected = [1.0]
    for _ in range(6):
        t = expected[-1]
        expected.append(t * 0.8 if t > 0.5 else t)
    seen = [float(pool.temperature[slot])]
    for _ in range(6):
        pool.learn(np.array([slot, idle]))  # idle has no data: it does not learn, its temperature stays
        seen.append(float(pool.temperature[slot]))
    np.testing.assert_allclose(seen, expected, rtol=1e-12)
    np.testing.assert_allclose(seen[:4], [1.0, 0.8, 0.64, 0.512], rtol=1e-12)
    assert seen[4] == pytest.approx(0.4096) and seen[4:] == [seen[4]] * 3  # decays once past 0.512, then stops
    assert pool.temperature[idle] == 1.0


def test_temperature_decay_override() -> None:
    pool = AgentPool(small_cfg(), S_DIM, N_ACT)
    pool.temperature_decay = 0.5
    slot = pool.add("v", 0)
    fill(pool, slot, np.random.default_rng(0), 20)
    pool.learn(np.array([slot]))
    pool.learn(np.array([slot]))
    assert pool.temperature[slot] == pytest.approx(0.25)


# ---- (f) Boltzmann -------------------------------------------------------------------------------------------


def test_boltzmann_probabilities() -> None:
    q = np.array([1.0, 2.0, 0.0])
    p = boltzmann_probabilities(q, 1.0)
    np.testing.assert_allclose(p, np.exp(q) / np.exp(q).sum(), rtol=1e-12)
    np.testing.assert_allclose(boltzmann_probabilities(q, 1e-6), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(boltzmann_probabilities(q, 1e6), [1 / 3] * 3, rtol=1e-5)
    assert np.isfinite(boltzmann_probabilities(np.array([1e6, -1e6]), 1e-3)).all()


def test_low_temperature_acts_greedily() -> None:
    pool = AgentPool(small_cfg(), S_DIM, N_ACT)
    slots = np.array([pool.add(f"v{k}", k) for k in range(4)])
    rng = np.random.default_rng(0)
    for _ in range(10):
        states = rng.random((4, S_DIM)).astype(np.float32)
        greedy = pool.q_values(slots, states).argmax(axis=1)
        np.testing.assert_array_equal(pool.act(slots, Observations(states, np.full(4, 1e-6))), greedy)


def test_high_temperature_explores() -> None:
    pool = AgentPool(small_cfg(), S_DIM, N_ACT)
    slot = pool.add("v", 0)
    state = np.random.default_rng(0).random((1, S_DIM)).astype(np.float32)
    actions = [int(pool.act(np.array([slot]), Observations(state, np.array([1e4])))[0]) for _ in range(300)]
    counts = np.bincount(actions, minlength=N_ACT)
    assert counts.min() > 60  # ~uniform over 3 actions


def test_act_deterministic_for_seed() -> None:
    def run(seed: int) -> list[int]:
        pool = AgentPool(small_cfg(), S_DIM, N_ACT)
        slot = pool.add("v", seed)
        states = np.random.default_rng(7).random((50, S_DIM)).astype(np.float32)
        return [int(pool.act(np.array([slot]), Observations(states[i : i + 1], np.array([1.0])))[0]) for i in range(50)]

    assert run(5) == run(5)
    assert run(5) != run(6)
    assert len(AgentPool(small_cfg(), S_DIM, N_ACT).act(np.zeros(0, np.int64), Observations(np.zeros((0, S_DIM))))) == 0


# ---- (g) the fused Adam step against torch.optim.Adam ---------------------------------------------------


@pytest.mark.parametrize("clip", [8.0, 1e-3])  # 1e-3: the gradient clip is active
def test_fused_update_matches_torch_adam(clip: float) -> None:
    cfg = small_cfg(gamma=0.9, grad_clip_norm=clip, weight_decay=1e-2, lr=1e-2, adam_betas=(0.8, 0.95),
                    adam_eps=1e-6, target_tau=0.1)
    pool = AgentPool(cfg, S_DIM, N_ACT)
    slots = np.array([pool.add("a", 0), pool.add("b", 1)])
    for k, slot in enumerate(slots):
        fill(pool, slot, np.random.default_rng(20 + k), 50)
    layout: Layout = pool.layout
    k = 1  # check agent "b", learning in a batch with "a"
    slot = int(slots[k])

    # a plain copy of agent b's parameters, optimised by torch.optim.Adam
    param = torch.nn.Parameter(pool.online[slot].clone().unsqueeze(0))
    target = pool.target[slot].clone().unsqueeze(0)
    opt = torch.optim.Adam([param], lr=cfg.lr, betas=cfg.adam_betas, eps=cfg.adam_eps,
                           weight_decay=cfg.weight_decay)
    rng = copy.deepcopy(pool.rngs[slot])
    rng_a = copy.deepcopy(pool.rngs[int(slots[0])])
    for step in range(3):
        rng_a.choice(int(pool.buf_size[slots[0]]), cfg.batch_size, replace=False)  # keep a's stream in step
        idx = rng.choice(int(pool.buf_size[slot]), cfg.batch_size, replace=False)
        s = torch.from_numpy(pool.buf_s[slot, idx]).unsqueeze(0)
        a = torch.from_numpy(pool.buf_a[slot, idx]).unsqueeze(0)
        r = torch.from_numpy(pool.buf_r[slot, idx]).unsqueeze(0)
        s2 = torch.from_numpy(pool.buf_s2[slot, idx]).unsqueeze(0)
        with torch.no_grad():
            a_star = forward(layout, param, s2).argmax(-1, keepdim=True)
            y = r + cfg.gamma * forward(layout, target, s2).gather(-1, a_star).squeeze(-1)
        opt.zero_grad()
        q = forward(layout, param, s).gather(-1, a.unsqueeze(-1)).squeeze(-1)
        loss = F.smooth_l1_loss(q, y)
        loss.backward()
        norm = float(param.grad.norm())
        torch.nn.utils.clip_grad_norm_([param], clip)
        opt.step()
        with torch.no_grad():
            target.lerp_(param, cfg.target_tau)

        stats = pool.learn(slots)
        assert stats["td_loss"][k] == pytest.approx(loss.item(), rel=1e-5)
        if clip < 1:
            assert norm > clip  # the clip was really exercised
        np.testing.assert_allclose(pool.online[slot].numpy(), param.detach()[0].numpy(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(pool.target[slot].numpy(), target[0].numpy(), rtol=1e-5, atol=1e-6)
        st = opt.state[param]
        np.testing.assert_allclose(pool.adam_m[slot].numpy(), st["exp_avg"][0].numpy(), rtol=1e-4, atol=1e-8)
        np.testing.assert_allclose(pool.adam_v[slot].numpy(), st["exp_avg_sq"][0].numpy(), rtol=1e-4, atol=1e-12)
        assert float(pool.adam_step[slot]) == step + 1 == float(st["step"])
        assert pool.updates[slot] == step + 1


def test_update_reduces_loss_on_same_batch() -> None:
    pool = AgentPool(small_cfg(gamma=0.0, lr=1e-3), S_DIM, N_ACT)
    slot = pool.add("v", 0)
    fill(pool, slot, np.random.default_rng(0), 16)  # exactly one batch: every step sees all of it

    def loss() -> float:
        s = torch.from_numpy(pool.buf_s[slot, :16]).unsqueeze(0)
        a = torch.from_numpy(pool.buf_a[slot, :16]).unsqueeze(0)
        r = torch.from_numpy(pool.buf_r[slot, :16]).unsqueeze(0)
        with torch.no_grad():
            q = forward(pool.layout, pool.online[slot : slot + 1], s).gather(-1, a.unsqueeze(-1)).squeeze(-1)
        return float(F.smooth_l1_loss(q, r))

    before = loss()
    reported = pool.learn(np.array([slot]))["td_loss"][0]
    assert reported == pytest.approx(before, rel=1e-5)
    assert loss() < before


@pytest.mark.parametrize("replay_a", [5, None])
def test_malformed_replay_raises_agent_state_error(replay_a) -> None:
    pool, _ = trained_pool(seed=0, steps=0)
    state = pool.export_state("v0")
    state["replay"] = {**state["replay"], "a": replay_a}
    with pytest.raises(AgentStateError):
        pool.validate_state(state)


# ---- moving an agent between pools (hosts) --------------------------------------------------------------------
def _live(pool: AgentPool, vid: str, rng: np.random.Generator, steps: int) -> list[int]:
    """Act, store and learn `steps` times (the host's loop); returns the actions drawn."""
    slot, actions = pool.slot(vid), []
    for _ in range(steps):
        s, _, r = bandit(rng, 1)
        a = int(pool.act(np.array([slot]), Observations(s))[0])
        pool.store(slot, s[0], a, float(r[0]), s[0])
        pool.learn(np.array([slot]))
        actions.append(a)
    return actions


def test_a_moved_agent_continues_exactly_as_if_it_had_stayed() -> None:
    """State plus stream is the whole agent: a full (wrapped) buffer, its sampling and its action draws."""
    cfg = small_cfg(buffer_size=30, batch_size=8, learning_starts=8)
    src = AgentPool(cfg, S_DIM, N_ACT)
    src.add("v", 3)
    _live(src, "v", np.random.default_rng(0), 47)  # the buffer wraps: ptr != 0
    assert src.buf_size[src.slot("v")] == 30 and src.buf_ptr[src.slot("v")] == 17
    state, stream = src.export_state("v"), src.export_stream("v")
    dst = AgentPool(cfg, S_DIM, N_ACT)
    dst.add("other", 1)  # the moved agent lands in another slot
    dst.add("v", 999, state, stream)  # a different seed: the stream, not the seed, must win
    stayed = _live(src, "v", np.random.default_rng(5), 40)
    moved = _live(dst, "v", np.random.default_rng(5), 40)
    assert moved == stayed
    full_state_equal(dst.export_state("v"), src.export_state("v"))
    assert dst.export_stream("v") == src.export_stream("v")


def test_without_the_stream_or_the_replay_ptr_a_moved_agent_drifts() -> None:
    """Why both travel: drop either and the agent's future differs (so the test above can fail)."""
    cfg = small_cfg(buffer_size=30, batch_size=8, learning_starts=8)
    src = AgentPool(cfg, S_DIM, N_ACT)
    src.add("v", 3)
    _live(src, "v", np.random.default_rng(0), 47)
    state, stream = src.export_state("v"), src.export_stream("v")
    no_ptr = {k: v for k, v in state.items() if k != "replay_ptr"}
    reseeded, unrotated = AgentPool(cfg, S_DIM, N_ACT), AgentPool(cfg, S_DIM, N_ACT)
    reseeded.add("v", 3, state)
    unrotated.add("v", 3, no_ptr, stream)
    stayed = _live(src, "v", np.random.default_rng(5), 40)
    assert _live(reseeded, "v", np.random.default_rng(5), 40) != stayed
    _live(unrotated, "v", np.random.default_rng(5), 40)
    assert not np.array_equal(unrotated.export_state("v")["online"], src.export_state("v")["online"])


def test_stream_round_trip_and_rejects() -> None:
    rng = np.random.default_rng(42)
    rng.random(3)
    rng.integers(10, size=5, dtype=np.uint32)  # leaves a buffered half word (has_uint32)
    words = export_stream(rng)
    assert len(words) == 6 and all(0 <= w < 2**64 for w in words)
    copy_ = generator_of(words)
    np.testing.assert_array_equal(copy_.random(10), rng.random(10))
    good = export_stream(rng)
    bad = [good[:5], [*good[:3], good[3] - 1, *good[4:]], [*good[:4], 2, good[5]], [-1, *good[1:]],
           [2**64, *good[1:]], [float(good[0]), *good[1:]], "abc"]
    pool = AgentPool(small_cfg(), S_DIM, N_ACT)
    for words in bad:
        with pytest.raises(AgentStateError):
            generator_of(words)  # type: ignore[arg-type]
        with pytest.raises(AgentStateError):
            pool.add("v", 1, None, words)  # type: ignore[arg-type]
        assert "v" not in pool and len(pool) == 0


@pytest.mark.parametrize("ptr", [-1, 30, 7, 3.0])
def test_replay_ptr_that_does_not_fit_is_rejected(ptr) -> None:
    pool = AgentPool(small_cfg(buffer_size=30, batch_size=8, learning_starts=8), S_DIM, N_ACT)
    pool.add("v", 3)
    fill(pool, 0, np.random.default_rng(0), 12)  # 12 of 30: ptr must be 12
    state = {**pool.export_state("v"), "replay_ptr": ptr}
    with pytest.raises(AgentStateError, match="replay_ptr"):
        pool.validate_state(state)
