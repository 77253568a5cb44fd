"""services/pt_simulator/sides.py against a fake Service: requests per host/RSU, replies checked, a silent host's
tasks decided again on another host, a late decision counted."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from proto import Keys, RejectCounter
from proto.messages import (
    Ack,
    DecideReply,
    DecideRequest,
    Decision,
    Learned,
    OffloadReply,
    OffloadResult,
    RsuRestore,
)
from services.common import BadReply, Rejected, RemoteError, Repliers
from services.pt_simulator.sides import RsuLost, SideTimeouts, ZenohAgents, ZenohServers
from services.rsu_server.service import RsuServer
from twinloop.servers import Offload, ServerInputError, ServerQueue
from twinloop.tick import MissingReply, TaskBatch
from twinloop.world import DueTasks


class FakeService:
    """start_request answers at once through `answer(key, msg)`; collect hands the answer back."""

    def __init__(self, answer) -> None:
        self.keys = Keys("unit")
        self.stop = threading.Event()
        self.answer = answer
        self.sent: list[tuple[str, object]] = []
        self.bad: list[str] = []
        self.rejects = RejectCounter("unit")
        self.repliers = Repliers(self.rejects)
        self.named: dict[str, str | None] = {}  # key -> the replier its last collection took replies from
        self.ride_outs: list[bool] = []  # each ride_out_router_outage's settle

    def start_request(self, key, msg, timeout=30.0):
        self.sent.append((key, msg))
        return key, msg

    def collect(self, key, replies, reply_type, replier=None):
        self.named[key] = replier
        got = self.answer(*replies)
        if isinstance(got, Exception):
            raise got
        return [] if got is None else [got]

    def request(self, key, msg, reply_type, timeout=30.0, replier=None):
        return self.collect(key, self.start_request(key, msg, timeout), reply_type, replier)

    def bad_reply(self, key, exc):
        self.bad.append(key)
        raise BadReply(f"{key}: {exc}")

    def ride_out_router_outage(self, settle=True):  # the router never goes here
        self.ride_outs.append(settle)

    def retry_while_peers_return(self, attempt):
        attempt()


def _batch(vids: list[str]) -> TaskBatch:
    n = len(vids)
    due = DueTasks(np.arange(n), vids, np.arange(n), np.zeros((n, 2)), np.zeros(n, dtype=np.int64),
                   np.full(n, 1e9), np.full(n, 1e6), np.arange(10, 10 + n))
    return TaskBatch(3, 1.5, due, np.full((n, 2), 1e7), np.array([1e9, 1e9]), np.zeros(2), None)


class FakePlacement:
    def __init__(self, host_of: dict[str, str]) -> None:
        self.host_of = host_of
        self.failed: list[str] = []

    def host_failed(self, host: str) -> None:
        self.failed.append(host)
        for vid, h in self.host_of.items():
            if h == host:
                self.host_of[vid] = "b"


def _local_everywhere(key: str, msg: DecideRequest) -> DecideReply:
    return DecideReply(decisions=[Decision(vid=t.vid, task_id=t.task_id, action=0, local_compute_s=0.25)
                                  for t in msg.tasks])


def test_decisions_come_back_in_task_order_and_a_silent_host_is_replaced() -> None:
    def answer(key, msg):
        return None if "/host/a/" in key else _local_everywhere(key, msg)

    svc = FakeService(answer)
    placement = FakePlacement({"v0": "a", "v1": "b", "v2": "a"})
    agents = ZenohAgents(svc, placement, 2, SideTimeouts(), decide_deadline_s=None)
    out = agents.decide(_batch(["v0", "v1", "v2"]))
    assert placement.failed == ["a"] and out.actions.tolist() == [0, 0, 0]
    assert out.local_compute_s.tolist() == [0.25] * 3
    asked_b = [m for k, m in svc.sent if "/host/b/" in k]
    assert [[t.vid for t in m.tasks] for m in asked_b] == [["v1"], ["v0", "v2"]]  # decided again on b
    assert svc.named == {k.host_decide(h): k.host(h) for k in [svc.keys] for h in "ab"}  # each from its host only


def test_a_reply_that_is_not_the_requests_tasks_is_counted_and_the_tick_fails() -> None:
    svc = FakeService(lambda key, msg: DecideReply(decisions=[]))
    agents = ZenohAgents(svc, FakePlacement({"v0": "a"}), 2, SideTimeouts(), decide_deadline_s=None)
    with pytest.raises(MissingReply):
        agents.decide(_batch(["v0"]))
    # a answers garbage, and again when asked once more: it has failed; its task is asked again on b, which
    # answers garbage too: no decision at all
    assert svc.bad == ["twinloop/unit/host/a/decide"] * 2 + ["twinloop/unit/host/b/decide"]


def test_a_late_decision_is_counted_and_still_applied() -> None:
    svc = FakeService(_local_everywhere)
    agents = ZenohAgents(svc, FakePlacement({"v0": "a"}), 2, SideTimeouts(), decide_deadline_s=-1.0)
    assert agents.decide(_batch(["v0"])).actions.tolist() == [0] and agents.late_decisions == 1


def test_an_unacknowledged_outcome_fails_the_host() -> None:
    svc = FakeService(lambda key, msg: RemoteError("gone") if "/host/a/" in key else Learned())
    placement = FakePlacement({"v0": "a", "v1": "b"})
    ZenohAgents(svc, placement, 2, SideTimeouts(), None).outcome(_batch(["v0", "v1"]), np.zeros(2, dtype=np.int64),
                                                                np.ones(2))
    assert placement.failed == ["a"]


def test_the_hosts_learning_steps_add_up_into_the_ticks() -> None:
    steps = {"a": Learned(updates=2, sums={"td_loss": 3.0, "mean_q": -1.0}, outcomes=2, reward_sum=-4.0),
             "b": Learned(updates=1, sums={"td_loss": 1.5}, outcomes=1, reward_sum=-0.5)}
    svc = FakeService(lambda key, msg: steps[key.split("/host/")[1].split("/")[0]])
    agents = ZenohAgents(svc, FakePlacement({"v0": "a", "v1": "b"}), 2, SideTimeouts(), None)
    agents.outcome(_batch(["v0", "v1"]), np.zeros(2, dtype=np.int64), np.ones(2))
    assert agents.learned == Learned(updates=3, sums={"mean_q": -1.0, "td_loss": 4.5}, outcomes=3, reward_sum=-4.5)


def test_a_host_that_reported_another_local_time_is_counted_and_failed_before_the_next_decide() -> None:
    svc = FakeService(_local_everywhere)
    placement = FakePlacement({"v0": "a", "v1": "a", "v2": "b"})
    agents = ZenohAgents(svc, placement, 2, SideTimeouts(), decide_deadline_s=None)
    agents.faulty(3, ["v0", "v1"])  # the tick's outcomes still go to a, with the PT's latencies
    assert svc.rejects.counts == {"twinloop/unit/host/a/decide": 1} and placement.failed == []
    svc.sent.clear()
    agents.decide(_batch(["v0", "v2"]))
    assert placement.failed == ["a"] and all("/host/b/" in k for k, _ in svc.sent)
    agents.decide(_batch(["v0"]))
    assert placement.failed == ["a"]  # once


def test_an_rsu_that_reported_another_queue_is_counted_and_restored_from_the_mirror() -> None:
    fleet = RsuFleet(2)
    svc = FakeService(fleet.answer)
    servers = ZenohServers(svc, SideTimeouts(rsu_restart_s=5.0), lambda: "phase", fleet.mirror, "run-1")
    servers.restore_all(2)
    fleet.tick = 4
    fleet.copies[1].queue.load += 5e8  # its queue went astray (a fault, or a lie)
    servers.faulty(4, 1)
    restore = [m for k, m in svc.sent if k.endswith("/rsu/1/restore")][-1]
    assert (restore.tick, restore.load_cycles) == fleet.mirror(1)[::2] and servers.restores == 1
    assert svc.rejects.counts == {"twinloop/unit/rsu/1/offload": 1}
    tasks = {1: [Offload("v1", 41, 1.3e9)]}
    assert servers.offload(4, tasks) == {1: fleet.undisturbed[1].offload(4, tasks[1])}


def test_an_rsu_answering_malformed_offloads_is_restored_once_then_lost() -> None:
    def answer(key, msg):
        if isinstance(msg, RsuRestore):
            return Ack(ok=True)
        results = [OffloadResult(task_id=t.task_id, compute_s=1.0) for t in msg.tasks]
        if key.endswith("/rsu/1/offload"):
            results = results[:-1]  # one result short: malformed
        return OffloadReply(server=0, tick=msg.tick, results=results, load_cycles=5.0)

    svc = FakeService(answer)
    servers = ZenohServers(svc, SideTimeouts(), lambda: "phase", lambda j: (3, 1e9, 0.0), "run-1")
    servers.restore_all(2)
    good = servers.offload(3, {0: [Offload("v0", 1, 1e9)]})
    assert good[0].compute_s == {1: 1.0} and good[0].load_cycles == 5.0
    with pytest.raises(RsuLost, match="RSU 1 failed its offload again after its restore"):
        servers.offload(3, {0: [Offload("v0", 1, 1e9)], 1: [Offload("v1", 2, 1e9)]})
    assert svc.bad == ["twinloop/unit/rsu/1/offload"] * 2 and servers.restores == 1


class RsuFleet:
    """RSU processes behind a FakeService: each RSU j's live copy (None while dead), and the queue an undisturbed
    RSU would have, which is also the PT's mirror."""

    def __init__(self, n: int) -> None:
        self.copies: list[RsuServer | None] = [self._fresh(j) for j in range(n)]
        self.undisturbed = [ServerQueue(j, 2e9, 0.5, 1000) for j in range(n)]
        self.tick = 0
        self.back_after: dict[int, int] = {}  # RSU -> restore attempts it misses before its process is back

    @staticmethod
    def _fresh(j: int) -> RsuServer:
        return RsuServer(ServerQueue(j, 2e9, 0.5, 1000))

    def mirror(self, j: int) -> tuple[int, float, float]:
        q = self.undisturbed[j]
        q.drain_to(self.tick)
        return q.tick, float(q.rate), float(q.load)

    def answer(self, key: str, msg):
        j = int(key.split("/")[3])
        if self.copies[j] is None:
            if not isinstance(msg, RsuRestore) or self.back_after.get(j, 0) > 0:
                self.back_after[j] = self.back_after.get(j, 0) - isinstance(msg, RsuRestore)
                return None  # nobody serves the key: no reply
            self.copies[j] = self._fresh(j)  # the supervisor started it again
        try:
            return getattr(self.copies[j], key.rsplit("/", 1)[-1])(msg)
        except ServerInputError as exc:
            return Rejected(str(exc))


def test_an_rsu_restarted_mid_run_is_restored_from_the_mirror_and_answers_as_if_it_never_died() -> None:
    fleet = RsuFleet(2)
    servers = ZenohServers(FakeService(fleet.answer), SideTimeouts(rsu_restart_s=5.0), lambda: "phase", fleet.mirror, "run-1")
    servers.restore_all(2)
    for tick in range(1, 30):
        fleet.tick = tick
        if tick == 8:
            fleet.undisturbed[1].schedule(tick, 1e9)  # the world's rate changes first, then the RSU is told
            servers.rate_change(tick, 1, 1e9)
        if tick in (5, 12):
            fleet.copies[1] = None  # SIGKILL: its queue is gone with it
            fleet.back_after[1] = 2  # and its new process answers from the third restore on
        if tick == 20:
            fleet.copies[0] = None
            fleet.back_after[0] = 0
            fleet.undisturbed[0].schedule(tick, 3e9)
            servers.rate_change(tick, 0, 3e9)  # a rate change is what finds it dead
        tasks = {j: [Offload(f"v{j}", 10 * tick + j, 1.3e9 + 1e7 * tick)] for j in (0, 1)}
        got = servers.offload(tick, tasks)  # the mirror moves on after the tick's offloads, as the world's does
        assert got == {j: fleet.undisturbed[j].offload(tick, batch) for j, batch in tasks.items()}
    # every restore attempt is a new epoch (two missed per restart of RSU 1)
    assert servers.restores == 3 and servers.epochs == {0: 2, 1: 7}


def test_rsus_whose_tokens_came_back_together_ride_out_the_router_once() -> None:
    """A router restart brings every RSU's token back at once: they are restored after one ride-out with its
    settle (0.5 s), not one each (16 RSUs: 8 s of a hold or a tick)."""
    fleet = RsuFleet(3)
    svc = FakeService(fleet.answer)
    servers = ZenohServers(svc, SideTimeouts(rsu_restart_s=5.0), lambda: "phase", fleet.mirror, "run-1")
    servers.restore_all(3)
    assert svc.ride_outs == []  # at the start: the PT has just waited for its router
    for j in range(3):
        servers.on_rsu_token(f"twinloop/unit/alive/rsu/{j}", True)
    servers.restore_restarted()
    assert svc.ride_outs == [True, False, False, False] and servers.restores == 3
    servers.restore_restarted()  # nothing came back since
    assert len(svc.ride_outs) == 4


def test_an_rsu_that_does_not_come_back_is_lost_within_its_bound() -> None:
    fleet = RsuFleet(1)
    servers = ZenohServers(FakeService(fleet.answer), SideTimeouts(rsu_restart_s=0.3), lambda: "phase", fleet.mirror, "run-1")
    servers.restore_all(1)
    fleet.tick = 1
    fleet.copies[0], fleet.back_after[0] = None, 10**6
    with pytest.raises(RsuLost, match=r"RSU 0 was not back within 0.3 s \(tick 1's offload failed; last: .*no answer"):
        servers.offload(1, {0: [Offload("v0", 1, 1e9)]})


def test_a_token_of_no_rsu_of_the_run_is_counted_never_raised() -> None:
    svc = FakeService(lambda key, msg: Ack(ok=True))
    servers = ZenohServers(svc, SideTimeouts(), lambda: "phase", lambda j: (0, 1e9, 0.0), "run-1")
    servers.restore_all(2)
    for name in ("7", "x", "-1"):
        servers.on_rsu_token(f"twinloop/unit/alive/rsu/{name}", True)
    servers.on_rsu_token("twinloop/unit/alive/rsu/1", True)  # a restored RSU's new process: restored next boundary
    assert svc.rejects.total() == 3 and servers.health.states == {0: "serving", 1: "restarted"}
    servers.restore_restarted()
    assert servers.health.states == {0: "serving", 1: "serving"} and servers.restores == 1
