"""services/pt_simulator/sides.py against a fake Service: requests per host/RSU, replies checked, a silent host's
tasks decided again on another host, a late decision counted."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from proto import Keys
from proto.messages import (
    Ack,
    DecideReply,
    DecideRequest,
    Decision,
    OffloadReply,
    OffloadRequest,
    OffloadResult,
)
from services.common import BadReply, RemoteError
from services.pt_simulator.sides import SideTimeouts, ZenohAgents, ZenohServers
from twinloop.servers import Offload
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

    def start_request(self, key, msg, timeout=30.0):
        self.sent.append((key, msg))
        return key, msg

    def collect(self, key, replies, reply_type):
        got = self.answer(*replies)
        if isinstance(got, Exception):
            raise got
        return [] if got is None else [got]

    def request(self, key, msg, reply_type, timeout=30.0):
        return self.collect(key, self.start_request(key, msg, timeout), reply_type)

    def bad_reply(self, key, exc):
        self.bad.append(key)
        raise BadReply(f"{key}: {exc}")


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


def test_a_reply_that_is_not_the_requests_tasks_is_counted_and_the_tick_fails() -> None:
    svc = FakeService(lambda key, msg: DecideReply(decisions=[]))
    agents = ZenohAgents(svc, FakePlacement({"v0": "a"}), 2, SideTimeouts(), decide_deadline_s=None)
    with pytest.raises(MissingReply):
        agents.decide(_batch(["v0"]))
    # a's garbage makes it failed; its task is asked again on b, which answers garbage too: no decision at all
    assert svc.bad == ["twinloop/unit/host/a/decide", "twinloop/unit/host/b/decide"]


def test_a_late_decision_is_counted_and_still_applied() -> None:
    svc = FakeService(_local_everywhere)
    agents = ZenohAgents(svc, FakePlacement({"v0": "a"}), 2, SideTimeouts(), decide_deadline_s=-1.0)
    assert agents.decide(_batch(["v0"])).actions.tolist() == [0] and agents.late_decisions == 1


def test_an_unacknowledged_outcome_fails_the_host() -> None:
    svc = FakeService(lambda key, msg: RemoteError("gone") if "/host/a/" in key else Ack(ok=True))
    placement = FakePlacement({"v0": "a", "v1": "b"})
    ZenohAgents(svc, placement, 2, SideTimeouts(), None).outcome(_batch(["v0", "v1"]), np.zeros(2, dtype=np.int64),
                                                                np.ones(2))
    assert placement.failed == ["a"]


def test_offload_replies_are_checked_per_rsu() -> None:
    def answer(key, msg: OffloadRequest):
        results = [OffloadResult(task_id=t.task_id, compute_s=1.0) for t in msg.tasks]
        if key.endswith("/rsu/1/offload"):
            results = results[:-1]  # one result short: malformed
        return OffloadReply(server=0, tick=msg.tick, results=results, load_cycles=5.0)

    svc = FakeService(answer)
    servers = ZenohServers(svc, SideTimeouts(), lambda: "phase")
    replies = servers.offload(3, {0: [Offload("v0", 1, 1e9)], 1: [Offload("v1", 2, 1e9)]})
    assert set(replies) == {0} and replies[0].compute_s == {1: 1.0} and replies[0].load_cycles == 5.0
    assert svc.bad == ["twinloop/unit/rsu/1/offload"]
