"""services.vehicle_agent.service: the VehicleHost logic without Zenoh (assign, release, decide, outcome, agent
state), the agent-state queryables' bookkeeping, and a host waiting for its join time on a real embedded router."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
import torch
from helpers import ready

from proto import ProtoError, decode_agent_blob, encode, encode_agent_blob
from proto.codec import _checksum
from proto.messages import Ack, Assign, DecideRequest, Outcome, OutcomeRequest, Release, TaskIn
from services.vehicle_agent.service import AgentQueryables, VehicleHost
from twinloop import physics
from twinloop.agent import AgentPool
from twinloop.errors import InputError
from twinloop.scenario import AgentConfig, load_scenario

torch.set_num_threads(1)


# ---- VehicleHost --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sc():
    return load_scenario("reference")


def _host(sc) -> VehicleHost:
    return VehicleHost(sc, "d3qn", True, 2, "run-1")


def _assign(vid: str = "v1", number: int = 1, **kw) -> Assign:
    base = {"run_id": "run-1", "epoch": 1, "vid": vid, "number": number, "rate_hz": 8e8, "load_cycles": 2e8, "tick": 0, "agent_seed": 100 + number}
    base.update(kw)
    return Assign(**base)


def _request(sc, tick: int, vids: list[str], task0: int, rng: np.random.Generator, **kw) -> DecideRequest:
    n = sc.n_servers
    tasks = [TaskIn(vid=v, task_id=task0 + i, data_bits=float(rng.uniform(1e6, 2e7)),
                    demand_cycles=float(rng.uniform(5e8, 3e9)), uplink_bps=rng.uniform(1e6, 8e6, n).tolist())
             for i, v in enumerate(vids)]  # fmt: skip
    return DecideRequest(tick=tick, t=tick * sc.step_s, server_rate_hz=[s.rate_hz for s in sc.servers],
                         server_load_cycles=rng.uniform(0, 2e9, n).tolist(), tasks=tasks, **kw)


def _online(host: VehicleHost, vid: str) -> torch.Tensor:
    return host.agents.online[host.agents.slot(vid)].clone()


def test_assign_release_round_trip(sc) -> None:
    host = _host(sc)
    assert host.assign(_assign("v1", load_cycles=4e8, tick=2)).ok
    before = host.agents.export_state("v1")
    host.versions["v1"] = 3  # as after three twin syncs
    rel = host.release(Release(vid="v1", epoch=1, tick=5))
    assert rel.vid == "v1" and rel.rate_hz == 8e8
    load = np.float64(4e8)
    for _ in range(3):  # drained ticks 3, 4, 5
        load = physics.drain(load, np.float64(8e8), sc.step_s)
    assert rel.load_cycles == float(load)
    assert "v1" not in host.vehicles and "v1" not in host.agents
    agent, version, state = decode_agent_blob(rel.agent_blob, host.agents.layout.signature)
    assert agent == "v1" and version == 3
    for k in ("online", "target", "adam_m", "adam_v"):
        assert np.array_equal(state[k], before[k])
    # the blob carries the agent to another host unchanged
    other = _host(sc)
    assert other.assign(_assign("v1", rate_hz=rel.rate_hz, load_cycles=rel.load_cycles, tick=5,
                                agent_blob=rel.agent_blob)).ok
    assert torch.equal(other.agents.online[other.agents.slot("v1")], torch.from_numpy(before["online"]))
    assert other.vehicles["v1"].load == load and other.vehicles["v1"].tick == 5
    assert other.versions["v1"] == 3  # the same agent, so the same weight version


def test_a_moved_vehicle_draws_what_it_would_have_drawn(sc) -> None:
    """Release hands over the agent's random stream; the next host continues it (for the D3QN pool and
    the Random baseline alike), so where a vehicle runs never changes its actions."""
    for policy in ("d3qn", "random"):
        stay, leave, arrive = (VehicleHost(sc, policy, False, 0, "run-1") for _ in range(3))
        for host in (stay, leave):
            assert host.assign(_assign("v1")).ok
            host.decide(_request(sc, 1, ["v1"], 0, np.random.default_rng(1)))
        rel = leave.release(Release(vid="v1", epoch=1, tick=1))
        assert rel.stream is not None and len(rel.stream) == 6
        assert arrive.assign(_assign("v1", tick=1, agent_blob=rel.agent_blob, stream=rel.stream)).ok
        for tick in range(2, 40):
            a = stay.decide(_request(sc, tick, ["v1"], tick, np.random.default_rng(tick), temperature_override=5.0))
            b = arrive.decide(_request(sc, tick, ["v1"], tick, np.random.default_rng(tick), temperature_override=5.0))
            assert a == b, (policy, tick)


def test_an_assign_with_a_bad_stream_changes_nothing(sc) -> None:
    host = _host(sc)
    even_increment = [0, 1, 0, 2, 0, 0]
    with pytest.raises(InputError, match="stream"):
        host.assign(_assign("v1", stream=even_increment))
    assert "v1" not in host.vehicles and "v1" not in host.agents


def test_an_assign_of_a_new_run_drops_the_old_runs_vehicles_first(sc) -> None:
    """A PT restarted under compose starts a new run: its vehicles are not "already here" on a host that still
    holds the old run's agents, which are dropped (their run is over)."""
    host = _host(sc)
    assert host.assign(_assign("v1")).ok and host.assign(_assign("v2", 2)).ok
    assert host.assign(_assign("v1", run_id="run-2")) == Ack(ok=True)
    assert list(host.vehicles) == ["v1"] and host.run_id == "run-2" and host.versions == {"v1": 0}
    assert host.assign(_assign("v2", 2, run_id="run-2")).ok and sorted(host.vehicles) == ["v1", "v2"]


def test_capacity_full_and_duplicate(sc) -> None:
    host = _host(sc)
    assert host.assign(_assign("v1", 1)).ok and host.assign(_assign("v2", 2)).ok
    full = host.assign(_assign("v3", 3))
    assert not full.ok and full.error == "full"
    assert "v3" not in host.vehicles and "v3" not in host.agents
    host.release(Release(vid="v2", epoch=1, tick=0))
    dup = host.assign(_assign("v1", 1))
    assert not dup.ok and "already" in dup.error
    assert host.assign(_assign("v3", 3)).ok


def test_decide_actions_and_local_compute(sc) -> None:
    host = _host(sc)
    vids = ["v1", "v2"]
    for i, v in enumerate(vids):
        assert host.assign(_assign(v, i + 1, load_cycles=1e9 * (i + 1))).ok
    loads = {v: np.float64(1e9 * (i + 1)) for i, v in enumerate(vids)}
    rng = np.random.default_rng(5)
    seen_local = 0
    for tick in range(1, 41):
        for v in vids:  # the engine's per-tick drain of the vehicle's own queue
            loads[v] = physics.drain(loads[v], np.float64(8e8), sc.step_s)
        req = _request(sc, tick, vids, 10 * tick, rng, temperature_override=50.0)  # ~uniform actions
        reply = host.decide(req)
        assert [(d.vid, d.task_id) for d in reply.decisions] == [(t.vid, t.task_id) for t in req.tasks]
        for d, t in zip(reply.decisions, req.tasks, strict=True):
            assert 0 <= d.action < sc.n_actions
            if d.action == 0:
                seen_local += 1
                assert d.local_compute_s == float((loads[d.vid] + t.demand_cycles) / np.float64(8e8))
                loads[d.vid] = loads[d.vid] + t.demand_cycles
            else:
                assert d.local_compute_s is None
        for v in vids:
            assert host.vehicles[v].load == loads[v] and host.vehicles[v].tick == tick
    assert seen_local >= 1


def test_decide_rejects_bad_requests(sc) -> None:
    host = _host(sc)
    host.assign(_assign("v1"))
    rng = np.random.default_rng(0)
    with pytest.raises(InputError, match="vehicle ghost is not on this host"):
        host.decide(_request(sc, 1, ["ghost"], 0, rng))
    req = _request(sc, 1, ["v1"], 0, rng)
    with pytest.raises(InputError, match="server rates, loads"):
        host.decide(req.model_copy(update={"server_rate_hz": req.server_rate_hz[:-1]}))
    bad_task = req.tasks[0].model_copy(update={"uplink_bps": [1e6]})
    with pytest.raises(InputError, match="uplink rates"):
        host.decide(req.model_copy(update={"tasks": [bad_task]}))
    with pytest.raises(InputError, match="after the run's last tick"):
        host.decide(req.model_copy(update={"tick": sc.last_tick + 1}))
    with pytest.raises(InputError, match="after the run's last tick"):
        host.release(Release(vid="v1", epoch=1, tick=2**62))
    with pytest.raises(InputError, match="after the run's last tick"):
        host.assign(_assign("v2", tick=sc.last_tick + 1))
    assert host.core.pending == {} and host.vehicles["v1"].tick == 0 and set(host.vehicles) == {"v1"}  # nothing applied


def test_outcome_stores_and_learns_from_learning_starts(sc) -> None:
    host = _host(sc)
    host.assign(_assign("v1"))
    slot = host.agents.slot("v1")
    rng = np.random.default_rng(1)
    starts = sc.agent.learning_starts
    w0 = _online(host, "v1")
    for tick in range(1, starts + 3):
        reply = host.decide(_request(sc, tick, ["v1"], tick, rng))
        d = reply.decisions[0]
        assert d.task_id in host.core.pending
        learned = host.outcome(OutcomeRequest(tick=tick, outcomes=[
            Outcome(vid="v1", task_id=d.task_id, action=d.action, latency_s=0.1 * tick)]))
        assert d.task_id not in host.core.pending
        assert host.agents.buf_size[slot] == tick
        assert host.agents.buf_r[slot, tick - 1] == np.float32(-0.1 * tick)
        expected_updates = max(0, tick - starts + 1)
        assert host.agents.updates[slot] == expected_updates, tick
        # the answer carries the step's statistics (the run's training curve): one update once the buffer is ready
        assert (learned.updates, learned.outcomes) == (1 if expected_updates else 0, 1)
        assert learned.reward_sum == pytest.approx(-0.1 * tick) and ("td_loss" in learned.sums) == bool(expected_updates)
        if expected_updates == 0:
            assert torch.equal(_online(host, "v1"), w0)
    assert not torch.equal(_online(host, "v1"), w0)


def test_outcome_with_a_different_action_is_rejected(sc) -> None:
    host = _host(sc)
    host.assign(_assign("v1"))
    d = host.decide(_request(sc, 1, ["v1"], 0, np.random.default_rng(2))).decisions[0]
    with pytest.raises(InputError, match="action"):
        host.outcome(OutcomeRequest(tick=1, outcomes=[
            Outcome(vid="v1", task_id=d.task_id, action=(d.action + 1) % sc.n_actions, latency_s=0.1)]))
    # unknown tasks are ignored (the vehicle moved, or the host is not learning)
    assert host.outcome(OutcomeRequest(tick=1, outcomes=[Outcome(vid="v1", task_id=999, action=0,
                                                                 latency_s=1.0)])).outcomes == 0


def test_a_rejected_outcome_request_stores_nothing(sc) -> None:
    host = _host(sc)
    host.assign(_assign("v1"))
    host.assign(_assign("v2", number=2))
    reply = host.decide(_request(sc, 1, ["v1", "v2"], 0, np.random.default_rng(4)))
    good, bad = reply.decisions
    slots = [host.agents.slot("v1"), host.agents.slot("v2")]
    pending = dict(host.core.pending)
    with pytest.raises(InputError, match="action"):  # the second outcome is wrong: the first is not stored either
        host.outcome(OutcomeRequest(tick=1, outcomes=[
            Outcome(vid="v1", task_id=good.task_id, action=good.action, latency_s=0.2),
            Outcome(vid="v2", task_id=bad.task_id, action=(bad.action + 1) % sc.n_actions, latency_s=0.2)]))
    with pytest.raises(InputError, match="twice"):
        host.outcome(OutcomeRequest(tick=1, outcomes=[
            Outcome(vid="v1", task_id=good.task_id, action=good.action, latency_s=0.2)] * 2))
    assert host.core.pending == pending and list(host.agents.buf_size[slots]) == [0, 0]


def _donor_state(sc, **export) -> dict:
    donor = AgentPool(sc.agent, sc.state_dim, sc.n_actions, capacity=1)
    donor.add("other", seed=999)
    return donor.export_state("other", **export)


def test_set_state_applies_a_valid_blob(sc) -> None:
    host = _host(sc)
    host.assign(_assign("v1"))
    state = _donor_state(sc, optimizer=False, replay=False)
    assert not torch.equal(_online(host, "v1"), torch.from_numpy(state["online"]))
    ack = host.set_state("v1", encode_agent_blob("v1", 0, state))
    assert ack.ok and ack.version == 1 and host.versions["v1"] == 1
    slot = host.agents.slot("v1")
    assert torch.equal(host.agents.online[slot], torch.from_numpy(state["online"]))
    assert torch.equal(host.agents.target[slot], torch.from_numpy(state["target"]))
    assert host.set_state("v1", encode_agent_blob("v1", 0, state)).version == 2
    # get_state carries the version
    agent, version, _ = decode_agent_blob(host.get_state("v1"), host.agents.layout.signature)
    assert (agent, version) == ("v1", 2)


def _corrupt(blob: bytes) -> bytes:
    env = msgpack.unpackb(blob, raw=False)
    t = env["body"]["tensors"]["online"]
    t["data"] = bytes(b ^ 0xFF if i == 100 else b for i, b in enumerate(t["data"]))
    return msgpack.packb(env, use_bin_type=True)


def _nan_weights(blob: bytes) -> bytes:
    """A well-formed blob (good checksum) whose weights hold a NaN: only validate_state can catch it."""
    env = msgpack.unpackb(blob, raw=False)
    tensors = env["body"]["tensors"]
    arr = np.frombuffer(tensors["online"]["data"], dtype="<f4").copy()
    arr[3] = np.nan
    tensors["online"]["data"] = arr.tobytes()
    env["body"]["checksum"] = _checksum(tensors)
    return msgpack.packb(env, use_bin_type=True)


def test_set_state_rejects_and_leaves_the_agent_unchanged(sc) -> None:
    host = _host(sc)
    host.assign(_assign("v1"))
    good = encode_agent_blob("v1", 0, _donor_state(sc))
    small = AgentPool(AgentConfig(hidden=32, head_hidden=16), sc.state_dim, sc.n_actions, capacity=1)
    small.add("v1", seed=1)
    cases = {
        "checksum mismatch": _corrupt(good),
        "not msgpack": good[: len(good) // 2],
        "not 'v1'": encode_agent_blob("v2", 0, _donor_state(sc)),
        "architecture": encode_agent_blob("v1", 0, small.export_state("v1")),
        "NaN": _nan_weights(good),
    }
    slot = host.agents.slot("v1")
    before = {k: getattr(host.agents, k)[slot].clone() for k in ("online", "target", "adam_m", "adam_v")}
    buf_size = int(host.agents.buf_size[slot])
    for match, blob in cases.items():
        with pytest.raises(InputError, match=match):
            host.set_state("v1", blob)
        for k, t in before.items():
            assert torch.equal(getattr(host.agents, k)[slot], t), (match, k)
        assert int(host.agents.buf_size[slot]) == buf_size
        assert host.versions["v1"] == 0, match



# ---- waiting for the join time (--join-at), over a real embedded router --------------------------
def test_a_host_waiting_for_its_join_time_counts_a_malformed_clock_and_waits_on(pair) -> None:
    """vehicle_agent --join-at: a bad pt/clock sample is counted, not taken for the time; the right time is."""
    import threading

    from proto.messages import Clock
    from services.vehicle_agent.service import wait_for_clock

    pt, host = pair
    ready(host, pt)
    done = threading.Event()
    waiter = threading.Thread(target=lambda: (wait_for_clock(host, 8.0), done.set()), daemon=True)
    waiter.start()
    pub = pt.publisher(pt.keys.pt_clock)
    clock = lambda t: encode(Clock(tick=int(t * 2), t=t, phase=0, vehicles=1, hosts=1))  # noqa: E731
    for _ in range(50):  # until the subscriber is declared and sees samples
        pub.put(b"\x93garbage")
        pub.put(clock(7.5))
        if host.rejects.counts:
            break
        done.wait(0.1)
    assert dict(host.rejects.counts).get(host.keys.pt_clock, 0) >= 1
    assert not done.is_set()  # 7.5 s and garbage are not 8 s
    pub.put(clock(8.0))
    assert done.wait(5)


def test_host_settings_from_flags_and_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    from services.vehicle_agent.service import HostSettings

    monkeypatch.setenv("TWINLOOP_CAPACITY", "3")
    monkeypatch.setenv("TWINLOOP_JOIN_AT", "12.5")
    s = HostSettings.parse(["--host-id", "h1"])
    assert (s.host_id, s.capacity, s.join_at, s.hand_back_s) == ("h1", 3, 12.5, 20.0)
    assert HostSettings.parse(["--host-id", "h1", "--capacity", "0", "--hand-back-s", "5"]).hand_back_s == 5.0
    monkeypatch.setenv("TWINLOOP_JOIN_AT", "soon")
    with pytest.raises(SystemExit):  # a bad TWINLOOP_JOIN_AT is a clear error (exit 2)
        HostSettings.parse(["--host-id", "h1"])
    monkeypatch.delenv("TWINLOOP_JOIN_AT")
    with pytest.raises(SystemExit):
        HostSettings.parse(["--host-id", "h1", "--capacity", "-1"])


def test_a_repeated_release_gets_the_same_answer_and_a_fenced_copy_is_never_taken(sc) -> None:
    """The PT asks again when a release's answer was late: the same Released (the state is not lost). A release
    of a copy this host never got (its Assign is still on the way) fences it: that Assign is refused when it
    comes, so no vehicle has two live copies."""
    host = _host(sc)
    assert host.assign(_assign("v1", epoch=3)).ok
    first = host.release(Release(vid="v1", epoch=3, tick=2))
    assert host.release(Release(vid="v1", epoch=3, tick=2)) == first and "v1" not in host.vehicles
    with pytest.raises(ProtoError, match=r"v2 \(epoch 5\) is not on this host"):
        host.release(Release(vid="v2", epoch=5, tick=2))
    late = host.assign(_assign("v2", 2, epoch=5, tick=2))
    assert not late.ok and "epoch 5 was released already" in late.error and "v2" not in host.vehicles
    assert host.assign(_assign("v2", 2, epoch=6, tick=2)).ok  # a newer placement of it is welcome
    with pytest.raises(ProtoError, match="epoch 5"):
        host.release(Release(vid="v2", epoch=5, tick=3))  # not the copy held: the held one stays
    assert "v2" in host.vehicles


def test_a_checkpoint_copy_leaves_the_vehicle_and_a_later_incarnation_starts_afresh(sc) -> None:
    """The PT's checkpoint asks for a copy (Release.keep): the state a release would hand back, the vehicle
    staying. A resumed PT (the run's next incarnation) has every vehicle dropped at its first Assign; an Assign of
    an earlier incarnation is refused."""
    host = _host(sc)
    assert host.assign(_assign("v1", epoch=2)).ok and host.assign(_assign("v2", 2)).ok
    copy = host.release(Release(vid="v1", epoch=2, tick=3, keep=True))
    assert "v1" in host.vehicles and host.fenced == {} and copy.stream is not None
    assert decode_agent_blob(copy.agent_blob, host.signature, expect_agent="v1")[1] == 0  # its weight version
    with pytest.raises(ProtoError, match=r"v1 \(epoch 1\) is not on this host"):
        host.release(Release(vid="v1", epoch=1, tick=3, keep=True))
    assert host.release(Release(vid="v1", epoch=2, tick=3)).stream == copy.stream  # the real release: the same
    assert host.assign(_assign("v1", incarnation=1, agent_blob=copy.agent_blob, stream=copy.stream)).ok
    assert list(host.vehicles) == ["v1"] and host.incarnation == 1  # v2 of incarnation 0 was dropped first
    stale = host.assign(_assign("v3", 3, incarnation=0))
    assert not stale.ok and "incarnation 0 of run run-1 is over" in stale.error and "v3" not in host.vehicles


# ---- AgentQueryables ------------------------------------------------------------------------------
class _Queryable:
    """As zenoh's: a second undeclare raises."""

    def __init__(self, vid: str, undeclared: list[str]):
        self.vid, self.undeclared = vid, undeclared

    def undeclare(self) -> None:
        if self.vid in self.undeclared:
            raise RuntimeError("Undeclared queryable")
        self.undeclared.append(self.vid)


def test_a_release_answered_after_the_host_began_to_leave_finds_its_queryable_gone_without_an_error() -> None:
    """The swarm test's lost state: the leaving host saw its last vehicle gone (the release had let it go) and
    undeclared every queryable; the release, undeclaring its vehicle's again, failed and its answer was an error."""
    undeclared: list[str] = []
    queryables = AgentQueryables(lambda vid: _Queryable(vid, undeclared))
    for vid in ("v1", "v2", "v3"):
        queryables.add(vid)
    queryables.drop_all_but({"v1", "v3"})  # an Assign of a new run dropped v2
    assert undeclared == ["v2"]
    queryables.close()  # the host leaves ...
    queryables.drop(["v3"])  # ... while v3's release is still being answered
    queryables.drop(["v9"])  # a vehicle never here
    assert sorted(undeclared) == ["v1", "v2", "v3"]
