"""services.digital_twin.service without Zenoh: the DigitalTwin against a fake transport holding a real engine's
Phi (snapshot, train with the core's twin seed, sync with the core's sync content), its refusals, the settings."""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator

import numpy as np
import pytest
import torch
from helpers import grid_scenario

from proto import ProtoError, RejectCounter, decode_agent_blob, encode_agent_blob
from proto.keys import Keys
from proto.messages import (
    Ack,
    TwinJob,
    TwinJobRequest,
    TwinTrigger,
    VehicleState,
    WhatIfAsk,
    WhatIfRequest,
    WorldSnapshot,
)
from services.common import RemoteError, Repliers
from services.digital_twin.service import DigitalTwin, TwinSettings, ZenohTwinTransport
from twinloop.engine import Engine, Snapshot
from twinloop.layout import Layout
from twinloop.policies import OPTIMIZER_KEYS, REPLAY_KEYS
from twinloop.scenario import Scenario, parse_scenario
from twinloop.schedule import twin_seed
from twinloop.twin import TwinResult, train_in_twin
from twinloop.whatif import WhatIf

torch.set_num_threads(1)
SEED = 11
T_DT = 4.0


def _scenario(carries: str = "weights") -> Scenario:
    data = grid_scenario(0.05, small_agent=True).model_dump()
    for ph in data["phases"][:2]:
        ph["vehicles"] = 5
    data["phases"][1]["arrival_mean_s"] = 1.5  # plenty of transitions in a few simulated seconds
    data["twin"]["sync_carries"] = carries
    return parse_scenario(data)


@pytest.fixture(scope="module")
def phi() -> tuple[Scenario, Snapshot]:
    sc = _scenario()
    e = Engine(sc, 21)
    try:
        e.run_until(26.0)  # phase 1 (starts at 25 s)
        snap = e.snapshot()
    finally:
        e.close()
    assert len(snap.agents) == 5 and all("replay" in st for st in snap.agents.values())
    return sc, snap


class FakeTransport:
    """The PT, the RSUs and the hosts of one engine snapshot; pushed blobs are decoded and kept."""

    def __init__(self, sc: Scenario, snap: Snapshot):
        self.sc, self.snap, self.layout = sc, snap, Layout.of(sc)
        self.blobs = {vid: encode_agent_blob(vid, 3, st) for vid, st in snap.agents.items()}
        self.gone: set[str] = set()  # vehicles that left after the snapshot: nobody applies their sync
        self.cut_after: int | None = None  # the sync's transport fails after this many blobs
        self.pushed: dict[str, dict] = {}
        self.progress_seen: list[TwinJob] = []
        self.bad: list[str] = []
        self.checked: list[int] = []  # the ticks whose RSU queues were cross-checked
        self.differing: list[int] = []  # the RSUs that do not confirm the PT's snapshot

    def world(self) -> WorldSnapshot:
        s = self.snap
        return WorldSnapshot(
            time_s=s.time_s, tick=round(s.time_s / self.sc.step_s), phase=s.phase, server_xy=s.server_xy.tolist(),
            server_rate_hz=s.server_rate_hz.tolist(), server_load_cycles=s.server_load_cycles.tolist(),
            vehicles=[VehicleState(**v.__dict__) for v in s.vehicles], arrival_mean_s=s.arrival_mean_s,
            weights=s.weights, demand_multiplier=s.demand_multiplier, data_multiplier=s.data_multiplier,
            speed_factor=s.speed_factor,
        )  # fmt: skip

    def check_servers(self, world: WorldSnapshot) -> list[int]:
        self.checked.append(world.tick)
        return self.differing

    def agent_blobs(self, vids: list[str]) -> Iterator[tuple[str, bytes]]:
        return ((vid, self.blobs[vid]) for vid in vids if vid in self.blobs)

    def bad_blob(self, vid: str, exc: ProtoError):
        self.bad.append(vid)
        raise RemoteError(f"{vid}: malformed reply: {exc}")

    def push_blobs(self, blobs: Iterable[tuple[str, bytes]], applied: dict[str, bool]) -> None:
        for vid, blob in blobs:
            if len(self.pushed) == self.cut_after:
                raise RemoteError("the router went away")  # this blob was sent, its answer never comes
            self.pushed[vid] = decode_agent_blob(blob, self.layout.signature, expect_agent=vid)[2]
            applied[vid] = vid not in self.gone

    def progress(self, job: TwinJob) -> None:
        self.progress_seen.append(job)


def _same_state(a: dict, b: dict) -> bool:
    if set(a) != set(b):
        return False
    return all(_same_state(a[k], b[k]) if isinstance(a[k], dict) else np.array_equal(a[k], b[k]) for k in a)


def test_snapshot_train_sync_as_the_in_process_twin(phi) -> None:
    sc, snap = phi
    fake = FakeTransport(sc, snap)
    twin = DigitalTwin(fake, sc, SEED)
    job = twin.snapshot(TwinTrigger(job_id="j0", trigger_index=0, t_dt_s=T_DT, reason="test"))
    assert (job.state, job.trigger_index, job.snapshot_t, job.vehicles, job.t_dt_s) == \
        ("snapshotted", 0, snap.time_s, 5, T_DT)
    assert job.snapshot_bytes == sum(len(b) for b in fake.blobs.values())
    rebuilt = twin.snapshots["j0"]  # Phi as the engine took it: servers from the RSUs (sorted), agents whole
    np.testing.assert_array_equal(rebuilt.server_rate_hz, snap.server_rate_hz)
    np.testing.assert_array_equal(rebuilt.server_load_cycles, snap.server_load_cycles)
    assert rebuilt.vehicles == snap.vehicles
    assert all(_same_state(rebuilt.agents[v], snap.agents[v]) for v in snap.agents)
    with pytest.raises(ProtoError, match="not trained"):
        twin.sync(TwinJobRequest(job_id="j0"))
    twin.train(TwinJobRequest(job_id="j0"))
    twin.training.join(timeout=300)
    assert twin.jobs["j0"].state == "trained" and twin.status().jobs[0].progress_sim_s == T_DT
    assert fake.progress_seen[-1].state == "trained" and "j0" not in twin.snapshots
    # the core's seed of the run's first twin job: the same weights as the in-process twin trains
    ref = train_in_twin(sc, snap, twin_seed(SEED, 0), False, T_DT)
    result = twin.results["j0"]
    assert all(_same_state(result.agents[v], ref.agents[v]) for v in ref.agents)
    assert any(result.agents[v]["updates"] > snap.agents[v]["updates"] for v in snap.agents)  # it did learn
    fake.gone = {sorted(snap.agents)[0]}
    done = twin.sync(TwinJobRequest(job_id="j0"))
    assert (done.state, done.synced_agents, done.rejected_agents) == ("synced", 4, 1)
    assert done.applied_agents == sorted(snap.agents)[1:] and done.unconfirmed_agents == []
    # weights only (this scenario's sync_carries): no optimiser, no replay; the temperature is the twin's
    for vid, state in fake.pushed.items():
        assert not set(OPTIMIZER_KEYS + REPLAY_KEYS) & set(state)
        np.testing.assert_array_equal(state["online"], ref.agents[vid]["online"])
    with pytest.raises(ProtoError, match="not trained"):
        twin.sync(TwinJobRequest(job_id="j0"))
    second = twin.snapshot(TwinTrigger(job_id="j1", trigger_index=1, t_dt_s=T_DT))
    assert second.trigger_index == 1  # the schedule's index: that job trains with twin_seed(SEED, 1)


@pytest.mark.parametrize("carries", ["weights", "full"])
def test_sync_blobs_carry_what_the_scenario_says(phi, carries: str) -> None:
    _, snap = phi
    sc = _scenario(carries)
    twin = DigitalTwin(FakeTransport(sc, snap), sc, SEED)
    blobs = dict(twin.sync_blobs(TwinResult(agents=snap.agents)))
    assert set(blobs) == set(snap.agents)
    for vid, blob in blobs.items():
        agent, version, state = decode_agent_blob(blob, twin.signature, expect_agent=vid)
        assert (agent, version) == (vid, 0)
        if carries == "full":
            assert _same_state(state, snap.agents[vid])
        else:
            assert not set(OPTIMIZER_KEYS + REPLAY_KEYS) & set(state)
            assert _same_state(state, {k: v for k, v in snap.agents[vid].items() if k in state})


def test_refusals_change_nothing(phi) -> None:
    sc, snap = phi
    fake = FakeTransport(sc, snap)
    twin = DigitalTwin(fake, sc, SEED)
    with pytest.raises(ProtoError, match="no job"):
        twin.train(TwinJobRequest(job_id="nope"))
    victim = sorted(fake.blobs)[1]
    fake.blobs[victim] = fake.blobs[sorted(fake.blobs)[0]]  # another agent's blob under this vehicle's key
    with pytest.raises(RemoteError):
        twin.snapshot(TwinTrigger(job_id="j0", trigger_index=0))
    assert fake.bad == [victim] and twin.jobs == {} and twin.snapshots == {}
    fake.blobs[victim] = encode_agent_blob(victim, 0, snap.agents[victim])
    fake.differing = [3]  # an RSU that does not confirm the PT's queue changes nothing: the PT is the authority
    job = twin.snapshot(TwinTrigger(job_id="j0", trigger_index=0))
    held = twin.snapshots["j0"]
    assert np.array_equal(held.server_load_cycles, snap.server_load_cycles) and fake.checked
    assert np.array_equal(held.server_rate_hz, snap.server_rate_hz)
    assert job.t_dt_s == sc.twin.t_dt_s  # no T_DT given: the scenario's
    with pytest.raises(ProtoError, match="exists"):
        twin.snapshot(TwinTrigger(job_id="j0", trigger_index=0))
    # a client asking for snapshot after snapshot under new ids cannot make it hold Phi after Phi
    twin.snapshot(TwinTrigger(job_id="j1", trigger_index=1))
    with pytest.raises(ProtoError, match="holds 2 jobs' agent states already"):
        twin.snapshot(TwinTrigger(job_id="j2", trigger_index=2))
    assert set(twin.jobs) == {"j0", "j1"} and set(twin.snapshots) == {"j0", "j1"}


def test_settings_from_flags() -> None:
    s = TwinSettings.parse(["--zenoh", "tcp/h:1", "--deployment", "d1", "--agent-timeout-s", "5", "--agent-window", "8",
                            "--cancel-wait-s", "9"])
    assert (s.zenoh, s.deployment, s.agent_timeout_s, s.world_timeout_s, s.agent_window) == ("tcp/h:1", "d1", 5.0, 30.0, 8)
    assert s.cancel_wait_s == 9.0
    with pytest.raises(SystemExit):
        TwinSettings.parse(["--agent-window", "0"])


class WindowedService:
    """The parts of a Service the twin's transport uses: requests answered at collect, the most in flight kept;
    the PT's world names host session "a1" for every agent."""

    def __init__(self) -> None:
        self.keys = Keys("d")
        self.in_flight = self.most_in_flight = 0
        self.sent: list[str] = []
        self.repliers = Repliers(RejectCounter("d"))
        self.named: list[str | None] = []  # the replier each collection takes replies from

    def request(self, key: str, msg, reply_type, timeout: float):
        self.sent.append(key)
        vids = [f"v{i}" for i in range(10)]
        return [WorldSnapshot(time_s=0.0, tick=0, phase=0, server_xy=[[0.0, 0.0]], server_rate_hz=[1e9],
                              server_load_cycles=[0.0], vehicles=[], arrival_mean_s=1.0, weights=[1.0],
                              demand_multiplier=1.0, data_multiplier=1.0, speed_factor=1.0,
                              agent_sessions=dict.fromkeys(vids, "a1"), server_sessions=["b2"])]

    def publisher(self, key: str):
        return None

    def start_request(self, key: str, msg, timeout: float):
        assert timeout == 30.0  # each request bounded by the agent timeout
        self.in_flight += 1
        self.most_in_flight = max(self.most_in_flight, self.in_flight)
        self.sent.append(key)
        return key, msg

    def collect(self, key: str, call, reply_type, replier=None) -> list:
        self.in_flight -= 1
        self.named.append(replier)
        return [b"blob:" + key.encode()] if reply_type is None else [Ack(ok=True)]


def test_snapshot_and_sync_keep_at_most_a_window_of_agents_in_flight() -> None:
    vids = [f"v{i}" for i in range(10)]
    svc = WindowedService()
    transport = ZenohTwinTransport(svc, TwinSettings(agent_window=4))
    arrived = transport.agent_blobs(vids)
    assert svc.most_in_flight == 0  # nothing is asked before the first blob is wanted
    first = next(arrived)
    assert first == ("v0", b"blob:" + svc.keys.agent_state("v0").encode()) and svc.in_flight == 3  # v1-v3 pending: v4 goes out when the next blob is wanted
    blobs = [first, *arrived]
    assert [vid for vid, _ in blobs] == vids and svc.most_in_flight == 4 and svc.in_flight == 0
    svc.most_in_flight = 0
    applied: dict[str, bool] = {}
    transport.push_blobs(iter(blobs), applied)
    assert applied == {vid: True for vid in vids}
    assert svc.most_in_flight == 4 and len(svc.sent) == 21 and svc.sent[10] == svc.keys.pt_snapshot
    # every blob and every sync acknowledgement is taken only from the session the PT's world names for it
    assert svc.named == [svc.keys.agent_state(v) for v in vids] * 2
    assert svc.repliers.bound(svc.keys.root) == {**{svc.keys.agent_state(v): "a1" for v in vids},
                                                 svc.keys.rsu(0): "b2"}


class RsuAnswers:
    """RSU j answers status requests with `answers[j]` (a list of RsuStatus, or a RemoteError)."""

    def __init__(self, answers: dict) -> None:
        self.keys, self.answers, self.named = Keys("unit"), answers, {}
        self.rejects = RejectCounter("twin")

    def publisher(self, key: str):
        return None

    def start_request(self, key: str, msg, timeout: float):
        return int(key.split("/")[3])

    def collect(self, key: str, j: int, reply_type, replier=None) -> list:
        self.named[key] = replier
        if isinstance(self.answers[j], Exception):
            raise self.answers[j]
        return self.answers[j]


def test_the_rsus_only_cross_check_the_pts_snapshot_and_each_one_that_differs_is_counted() -> None:
    from proto.messages import RsuStatus

    world = WorldSnapshot(time_s=5.0, tick=10, phase=0, server_xy=[[0.0, 0.0]] * 4, server_rate_hz=[1e9, 2e9, 3e9, 4e9],
                          server_load_cycles=[0.0, 5e8, 0.0, 1e9], vehicles=[], arrival_mean_s=1.0, weights=[1.0],
                          demand_multiplier=1.0, data_multiplier=1.0, speed_factor=1.0)
    agrees = [RsuStatus(server=j, tick=10, rate_hz=world.server_rate_hz[j], load_cycles=world.server_load_cycles[j])
              for j in range(4)]
    svc = RsuAnswers({0: [agrees[0]], 1: [agrees[1].model_copy(update={"load_cycles": 6e8})],  # another backlog
                      2: [agrees[2].model_copy(update={"server": 3})],  # about another RSU
                      3: RemoteError("no answer")})
    transport = ZenohTwinTransport(svc, TwinSettings())
    assert transport.check_servers(world) == [1, 2, 3]
    assert svc.rejects.counts == {svc.keys.rsu_status(j): 1 for j in (1, 2, 3)}
    assert svc.named == {svc.keys.rsu_status(j): svc.keys.rsu(j) for j in range(4)}  # each from its own RSU


def test_a_cancelled_job_stops_training_frees_its_state_and_the_next_job_runs(phi) -> None:
    sc, snap = phi
    fake = FakeTransport(sc, snap)
    twin = DigitalTwin(fake, sc, SEED, cancel_wait_s=60.0)
    twin.snapshot(TwinTrigger(job_id="long", trigger_index=0, t_dt_s=100 * T_DT))
    twin.train(TwinJobRequest(job_id="long"))
    deadline = time.monotonic() + 120
    while not fake.progress_seen and time.monotonic() < deadline:  # it is training (its first progress report)
        time.sleep(0.05)
    job = twin.cancel(TwinJobRequest(job_id="long"))
    assert job.state == "failed" and job.error.startswith("cancelled") and 0 < job.progress_sim_s < 100 * T_DT
    assert not twin.training.is_alive() and twin.snapshots == {} and twin.results == {}
    assert twin.cancel(TwinJobRequest(job_id="long")) == job  # a finished job is left as it is
    twin.snapshot(TwinTrigger(job_id="next", trigger_index=0, t_dt_s=T_DT))
    twin.train(TwinJobRequest(job_id="next"))
    twin.training.join(timeout=300)
    assert twin.jobs["next"].state == "trained" and "next" in twin.results
    assert twin.cancel(TwinJobRequest(job_id="next")).error == "cancelled"  # trained, never synced: freed
    assert twin.results == {}
    with pytest.raises(ProtoError, match="no job"):
        twin.cancel(TwinJobRequest(job_id="nope"))


def test_a_sync_cut_half_way_records_which_agents_hold_the_state_and_which_may(phi) -> None:
    sc, snap = phi
    fake = FakeTransport(sc, snap)
    fake.cut_after = 2
    twin = DigitalTwin(fake, sc, SEED)
    twin.snapshot(TwinTrigger(job_id="j", trigger_index=0, t_dt_s=T_DT))
    twin.train(TwinJobRequest(job_id="j"))
    twin.training.join(timeout=300)
    with pytest.raises(RemoteError, match="router"):
        twin.sync(TwinJobRequest(job_id="j"))
    job = twin.jobs["j"]
    assert job.state == "failed" and job.error.startswith("sync: RemoteError")
    assert (job.synced_agents, job.applied_agents) == (2, sorted(fake.pushed))
    assert len(job.unconfirmed_agents) == 1 and job.unconfirmed_agents[0] not in fake.pushed  # sent, no answer
    assert twin.results == {}  # the trained agents are not kept for a retry


def test_a_snapshot_asks_again_for_an_agent_whose_host_was_not_yet_reachable(pair) -> None:
    """A vehicle placed just before the hold: its host's agent queryable reaches the router after the snapshot's
    first ask. The twin asks again (bounded) and gets the blob; one nobody ever answers is counted, not hung on."""
    import threading

    server, client = pair
    k = client.keys
    client.repliers.told({k.agent_state("v1"): str(server.session.info.zid()),
                          k.agent_state("v2"): str(server.session.info.zid())}, f"{k.root}/agent/")
    late = threading.Timer(0.15, lambda: server.serve(k.agent_state("v1"), lambda q: b"blob-of-v1"))
    late.start()
    try:
        got = list(ZenohTwinTransport(client, TwinSettings(agent_timeout_s=2.0)).agent_blobs(["v1", "v2"]))
    finally:
        late.cancel()
    assert got == [("v1", b"blob-of-v1")]
    assert client.rejects.counts == {k.agent_state("v2"): 1}  # never answered: left out of Phi, counted


@pytest.mark.slow
def test_a_twin_job_preempts_a_running_what_if_and_none_starts_while_a_job_is_open(phi) -> None:
    sc, snap = phi
    twin = DigitalTwin(FakeTransport(sc, snap), sc, SEED)
    twin.whatif(WhatIfAsk(whatif_id="w1", change=WhatIf(horizon_s=3600.0), snapshot="fresh"))
    with pytest.raises(ProtoError, match="what-if w1 runs: one at a time"):
        twin.whatif(WhatIfAsk(whatif_id="w2", change=WhatIf(horizon_s=5.0)))
    proc = twin.whatifs._proc
    job = twin.snapshot(TwinTrigger(job_id="j0", trigger_index=0, t_dt_s=T_DT))
    assert job.state == "snapshotted" and not proc.is_alive()
    record = twin.whatif_result(WhatIfRequest(whatif_id="w1"))
    assert (record.state, record.error, record.snapshot_t) == ("preempted", "preempted: twin job j0 started",
                                                               snap.time_s)
    assert twin.status().whatif == record
    with pytest.raises(ProtoError, match="busy with job j0"):
        twin.whatif(WhatIfAsk(whatif_id="w2", change=WhatIf(horizon_s=5.0), snapshot="latest"))
    assert twin.latest is twin.snapshots["j0"]  # the next what-if may ask from this job's Phi


def test_a_what_if_that_cannot_be_asked_is_refused_and_nothing_starts(phi) -> None:
    sc, snap = phi
    twin = DigitalTwin(FakeTransport(sc, snap), sc, SEED)
    with pytest.raises(ProtoError, match="no snapshot yet"):
        twin.whatif(WhatIfAsk(whatif_id="w1", change=WhatIf(horizon_s=5.0), snapshot="latest"))
    with pytest.raises(ProtoError, match=r"RSU\(s\) \[99\] do not exist"):
        twin.whatif(WhatIfAsk(whatif_id="w1", change=WhatIf(rsus_out=[99], horizon_s=5.0)))
    with pytest.raises(ProtoError, match="leaves none of the 5"):
        twin.whatif(WhatIfAsk(whatif_id="w1", change=WhatIf(vehicles=-5, horizon_s=5.0)))
    with pytest.raises(ProtoError, match="no what-if w1"):
        twin.whatif_result(WhatIfRequest(whatif_id="w1"))
    assert twin.whatifs.record is None and twin.whatifs._proc is None and twin.jobs == {}


def test_a_fresh_what_if_snapshot_stops_at_once_when_a_job_starts_meanwhile(phi) -> None:
    sc, snap = phi
    fake = FakeTransport(sc, snap)
    twin = DigitalTwin(fake, sc, SEED)
    blobs = fake.agent_blobs

    def a_job_starts_after_the_first(vids):
        for i, item in enumerate(blobs(vids)):
            if i == 1:
                twin.jobs_started += 1  # what DigitalTwin.snapshot does first
            yield item

    fake.agent_blobs = a_job_starts_after_the_first
    with pytest.raises(ProtoError, match="what-if w1: given up after 1 agents"):
        twin.whatif(WhatIfAsk(whatif_id="w1", change=WhatIf(horizon_s=5.0)))
    assert twin.whatifs.record is None and twin.whatifs._proc is None
