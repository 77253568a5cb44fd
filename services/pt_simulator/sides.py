"""The PT's adapters: the core tick's two sides and the placement's host transport, carried over Zenoh.

`ZenohAgents` is the agent side (host/<h>/decide and outcome, one query per host, all in flight at once),
`ZenohServers` the server side (rsu/<j>/restore, event and offload), `ZenohHosts` the placement's transport
(host/<h>/assign and release). Each reply is checked before it is used: a reply applies whole or not at all.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Callable

import numpy as np
from pydantic import PositiveFloat

from proto import ProtoError
from proto.messages import (
    Ack,
    Assign,
    DecideReply,
    DecideRequest,
    Decision,
    Learned,
    OffloadReply,
    OffloadRequest,
    OffloadTask,
    Outcome,
    OutcomeRequest,
    Release,
    Released,
    RsuEvent,
    RsuRestore,
    TaskIn,
)
from services.common import RemoteError, Service
from services.pt_simulator.placement import Placement
from services.pt_simulator.rsu_health import RsuHealth
from services.settings import Group
from twinloop.curves import STATS_MAX, LearningStep
from twinloop.servers import Offload, ServerReply
from twinloop.tick import Decisions, MissingReply, TaskBatch

log = logging.getLogger("twinloop.pt")


class SideTimeouts(Group):
    """How long the PT waits on its hosts and RSUs (`--sides.NAME`, `TWINLOOP_SIDES__NAME`)."""

    host_s: PositiveFloat = 15.0
    """a host silent this long on a tick's request has failed"""
    release_s: PositiveFloat = 5.0
    """a release (move, hand-back) not answered by then: the host is gone"""
    rsu_s: PositiveFloat = 60.0
    """an RSU's offload or rate change"""
    rsu_restore_s: PositiveFloat = 2.0
    """one restore of an RSU"""
    liveliness_s: PositiveFloat = 2.0
    """asking whether a host's token is there"""
    rsu_restart_s: PositiveFloat = 30.0
    """an RSU that failed a request must be back (restored) by then, or the run ends incomplete"""


class Stopping(Exception):
    """A tick cut short by shutdown (a host or RSU gone while the stack goes down together)."""


class RsuLost(MissingReply):
    """An RSU failed a request and no process took up its queue within `rsu_restart_s`: the run cannot go on."""


class ZenohHosts:
    """HostTransport over Zenoh."""

    def __init__(self, svc: Service, timeouts: SideTimeouts):
        self.svc, self.keys, self.timeouts = svc, svc.keys, timeouts

    def assign(self, host: str, msg: Assign) -> Ack:
        acks = self.svc.request(self.keys.host_assign(host), msg, Ack, timeout=self.timeouts.host_s,
                                replier=self.keys.host(host))
        if not acks:
            raise RemoteError(f"{self.keys.host_assign(host)}: no answer")
        return acks[0]

    def release(self, host: str, msg: Release) -> Released | None:
        got = self.svc.request(self.keys.host_release(host), msg, Released, timeout=self.timeouts.release_s,
                               replier=self.keys.host(host))
        return got[0] if got else None

    def release_many(self, host: str, msgs: list[Release]) -> dict[str, Released]:
        key = self.keys.host_release(host)
        calls = {m.vid: self.svc.start_request(key, m, timeout=self.timeouts.release_s) for m in msgs}
        out = {}
        for vid, replies in calls.items():
            try:
                got = self.svc.collect(key, replies, Released, replier=self.keys.host(host))
            except RemoteError as exc:
                log.warning("release of %s from %s failed: %s", vid, host, exc)
                continue
            if got:
                out[vid] = got[0]
        return out

    def fence(self, host: str, msgs: list[Release]) -> None:
        for m in msgs:
            self.svc.start_request(self.keys.host_release(host), m, timeout=self.timeouts.host_s)

    def alive(self, host: str) -> bool:
        """Asked again while a router outage lasts and within `RouterLink.peers_back_s` of its end: the outage took
        the host's token (this session's view of it) and brings it back once the host has reconnected."""
        found = False

        def ask() -> bool:
            nonlocal found
            replies = self.svc.session.liveliness().get(self.keys.alive("host", host),
                                                        timeout=self.timeouts.liveliness_s)
            found = any(r.ok is not None for r in replies)
            return found

        if not ask():
            self.svc.retry_while_peers_return(ask)
        return found


class ZenohAgents:
    """The agent side of the core tick: each host decides and learns for the vehicles it holds."""

    def __init__(self, svc: Service, placement: Placement, n_servers: int, timeouts: SideTimeouts,
                 decide_deadline_s: float | None):
        self.svc, self.keys, self.placement = svc, svc.keys, placement
        self.n_servers = n_servers
        self.timeouts = timeouts
        self.decide_deadline_s = decide_deadline_s  # realtime: a decision later than this is counted late
        self.late_decisions = 0
        self.learned: Learned | None = None  # this tick's learning steps, every host's added up (monitoring)
        self._faulty: set[str] = set()  # hosts that reported what the PT computes otherwise: failed next tick

    def faulty(self, tick: int, vids: list[str]) -> None:
        """The hosts of these vehicles reported a local computation time that is not the PT's: counted now and
        failed at the next decide (after this tick's outcomes, which carry the PT's latencies), as a host that
        stopped answering is."""
        for host in sorted({self.placement.host_of[vid] for vid in vids}):
            self.svc.rejects.reject(self.keys.host_decide(host), "decide reply: a local computation time is "
                                    f"not the PT's (tick {tick})")
            self._faulty.add(host)

    def decide(self, batch: TaskBatch) -> Decisions:
        for host in sorted(self._faulty):
            log.warning("host %s reported a local computation time other than the PT's: treating it as failed",
                        host, extra={"host": host})
            self.placement.host_failed(host)
        self._faulty.clear()
        deadline = None if self.decide_deadline_s is None else time.monotonic() + self.decide_deadline_s
        due = batch.due
        decisions = self._decide(batch, range(len(due)))
        if len(decisions) != len(due):
            # asked again first (a lost reply, say the router restarted: hosts answer a repeat as before); a host
            # that still does not answer has failed (killed, or cut off): its vehicles restart elsewhere from
            # their backups, and this tick's tasks of those vehicles are decided there
            def lost() -> list[int]:
                return [i for i in range(len(due)) if int(due.task_ids[i]) not in decisions]

            def ask_again() -> bool:
                decisions.update(self._decide(batch, lost()))
                return not lost()

            self.svc.retry_while_peers_return(ask_again)
            for host in sorted({self.placement.host_of[due.vids[i]] for i in lost()}):
                if self.svc.stop.is_set():
                    raise Stopping(f"tick {batch.tick}: host {host} gone while stopping")
                log.warning("host %s did not answer tick %d: treating it as failed", host, batch.tick, extra={"host": host})
                self.placement.host_failed(host)
            decisions.update(self._decide(batch, lost()))
        if deadline is not None and time.monotonic() > deadline:
            self.late_decisions += 1
        if len(decisions) != len(due):
            raise MissingReply(f"tick {batch.tick}: {len(decisions)}/{len(due)} decisions")
        ordered = [decisions[int(task)] for task in due.task_ids]
        return Decisions(np.array([d.action for d in ordered], dtype=np.int64),
                         np.array([np.nan if d.local_compute_s is None else d.local_compute_s for d in ordered]))

    def _decide(self, batch: TaskBatch, which) -> dict[int, Decision]:
        """Ask the hosts of tasks `which` (indices into the batch) for their decisions, one query per host."""
        due = batch.due
        by_host: dict[str, list[int]] = defaultdict(list)
        for i in which:
            by_host[self.placement.host_of[due.vids[i]]].append(i)
        server_rate, server_load = batch.server_rate.tolist(), batch.server_load.tolist()
        calls = {h: self.svc.start_request(self.keys.host_decide(h), DecideRequest(
            tick=batch.tick, t=batch.t, server_rate_hz=server_rate, server_load_cycles=server_load,
            temperature_override=batch.temperature, tasks=[
                TaskIn(vid=due.vids[i], task_id=int(due.task_ids[i]), data_bits=float(due.data[i]),
                       demand_cycles=float(due.demand[i]), uplink_bps=batch.uplink[i].tolist()) for i in idx]),
            timeout=self.timeouts.host_s) for h, idx in by_host.items()}  # fmt: skip
        decisions: dict[int, Decision] = {}
        for h, replies in calls.items():
            key = self.keys.host_decide(h)
            try:
                for reply in self.svc.collect(key, replies, DecideReply, replier=self.keys.host(h)):
                    self._check(key, reply, [int(due.task_ids[i]) for i in by_host[h]])
                    decisions.update({d.task_id: d for d in reply.decisions})
            except RemoteError as exc:
                log.warning("host %s: decide failed: %s", h, exc, extra={"host": h})
        return decisions

    def _check(self, key: str, reply: DecideReply, task_ids: list[int]) -> None:
        """A reply applies whole or not at all: exactly the tasks asked, each a valid action."""
        if sorted(d.task_id for d in reply.decisions) != sorted(task_ids):
            self.svc.bad_reply(key, ProtoError("decisions are not this request's tasks"))
        for d in reply.decisions:
            if d.action > self.n_servers or (d.action == 0) != (d.local_compute_s is not None):
                self.svc.bad_reply(key, ProtoError(f"task {d.task_id}: action {d.action} with local time "
                                                   f"{d.local_compute_s}"))

    def outcome(self, batch: TaskBatch, actions: np.ndarray, latency_s: np.ndarray) -> None:
        """Each host learns from its vehicles' latencies (sent to where each vehicle is now)."""
        due = batch.due
        by_host: dict[str, list[int]] = defaultdict(list)
        for i, vid in enumerate(due.vids):
            by_host[self.placement.host_of[vid]].append(i)
        unacknowledged = self._outcome(batch, actions, latency_s, by_host)
        if unacknowledged:  # asked again (hosts learn from a task once), then the silent ones have failed
            def ask_again() -> bool:
                unacknowledged[:] = self._outcome(batch, actions, latency_s,
                                                  {h: by_host[h] for h in unacknowledged})
                return not unacknowledged

            self.svc.retry_while_peers_return(ask_again)
        for h in unacknowledged:
            if self.svc.stop.is_set():
                raise Stopping(f"tick {batch.tick}: host {h} gone while stopping")
            log.warning("host %s did not acknowledge tick %d's outcomes: treating it as failed", h, batch.tick, extra={"host": h})
            self.placement.host_failed(h)

    def _add_learned(self, got: Learned) -> None:
        """A host's learning step joins the tick's (its statistics' sums add up; a repeat answers nothing new)."""
        was = self.learned or Learned()
        step = LearningStep(was.updates, dict(was.sums), was.outcomes, was.reward_sum).plus(
            LearningStep(got.updates, dict(got.sums), got.outcomes, got.reward_sum))
        self.learned = Learned(updates=step.updates, sums=dict(sorted(step.sums.items())[:STATS_MAX]),
                               outcomes=step.outcomes, reward_sum=step.reward_sum)

    def _outcome(self, batch: TaskBatch, actions: np.ndarray, latency_s: np.ndarray,
                 by_host: dict[str, list[int]]) -> list[str]:
        """Send each host its vehicles' outcomes; the hosts that did not acknowledge them."""
        due = batch.due
        calls = {h: self.svc.start_request(self.keys.host_outcome(h), OutcomeRequest(tick=batch.tick, outcomes=[
            Outcome(vid=due.vids[i], task_id=int(due.task_ids[i]), action=int(actions[i]),
                    latency_s=float(latency_s[i])) for i in idx]), timeout=self.timeouts.host_s)
            for h, idx in by_host.items()}  # fmt: skip
        silent = []
        for h, replies in calls.items():
            try:
                if not (answers := self.svc.collect(self.keys.host_outcome(h), replies, Learned,
                                                    replier=self.keys.host(h))):
                    raise RemoteError("no answer")
                self._add_learned(answers[0])
            except RemoteError as exc:
                log.warning("host %s: outcomes of tick %d: %s", h, batch.tick, exc, extra={"host": h})
                silent.append(h)
        return silent


class ZenohServers:
    """The server side of the core tick: one process per RSU, each restored from the world's exact mirror of
    its queue, at the start and whenever it failed a request or came back after a restart (`RsuHealth`'s table).

    `mirror(j)` is RSU j's (tick, rate, backlog) in the PT's world. It is exact between the world's advance and
    the end of a tick's offloads, which is where every restore happens (a tick's rate changes and offloads, the
    hooks before its tasks, a hold): a restored RSU then answers the retried request as the lost copy would
    have, bit for bit."""

    def __init__(self, svc: Service, timeouts: SideTimeouts, phase_name: Callable[[], str],
                 mirror: Callable[[int], tuple[int, float, float]], run_id: str):
        self.svc, self.keys, self.timeouts, self.run_id = svc, svc.keys, timeouts, run_id
        self.incarnation = 0  # the PT's resumes: a restore of a later one resets the RSU's epochs
        self.phase_name = phase_name  # the current phase's name, the reason logged by the RSU
        self.mirror = mirror
        self.health = RsuHealth(0, timeouts.rsu_restart_s)
        self.epochs: dict[int, int] = {}  # RSU -> the epoch of its last restore it confirmed
        self._attempts: dict[int, int] = defaultdict(int)  # RSU -> the last epoch sent (confirmed or not)
        self.restores = 0  # restores after the start: RSUs that failed a request or restarted

    # ---- restore -------------------------------------------------------------------------------
    def restore_all(self, n_servers: int, restores_before: int = 0) -> None:
        """Give every RSU its queue at the start (a fresh RSU process answers nothing before); `restores_before`:
        the restores a resumed PT's earlier incarnations counted."""
        self.health = RsuHealth(n_servers, self.timeouts.rsu_restart_s)
        for j in range(n_servers):
            self._restore_within(j, "the run starts", at_start=True)
        self.restores = restores_before

    def on_rsu_token(self, key: str, alive: bool) -> None:  # Zenoh callback: only record
        server = key.rsplit("/", 1)[-1]
        if not (server.isdigit() and int(server) in self.health.states):
            self.svc.rejects.reject(key, "rsu token: not an RSU of this run")
        elif alive:
            self.health.token_back(int(server))

    def restore_restarted(self) -> None:
        """Restore every RSU whose token came back since the last call (at a tick boundary or in a hold)."""
        restarted = self.health.due(time.monotonic())
        if not restarted:
            return
        self.svc.ride_out_router_outage()  # once for them all: a router's restart brings every token back at once
        for j in restarted:
            self._restore_within(j, "its token came back: its process or the router restarted", settle=False)

    def _restore_within(self, j: int, why: str, at_start: bool = False, settle: bool = True) -> None:
        """Restore RSU j from the mirror, asking again until it confirms or `RsuHealth` says it is lost."""
        if not at_start:
            self.svc.ride_out_router_outage(settle)
        started = time.monotonic()
        self.health.restoring(j, started)  # its deadline counts from a router that is there
        while True:
            try:
                self._restore(j)
                self.health.confirmed(j)
                if not at_start:
                    log.warning("RSU %d restored at tick %d, epoch %d, after %.2f s (%s)", j, self.mirror(j)[0],
                                self.epochs[j], time.monotonic() - started, why, extra={"rsu": j})
                return
            except RemoteError as exc:
                if self.svc.stop.is_set():
                    raise Stopping(f"RSU {j} gone while stopping") from None
                if self.health.unconfirmed(j, time.monotonic()) == "lost":
                    raise RsuLost(f"RSU {j} was not back within {self.timeouts.rsu_restart_s:g} s "
                                  f"({why}; last: {exc})") from None
            self.svc.stop.wait(0.2)

    def _restore(self, j: int) -> None:
        self._attempts[j] += 1  # every attempt a new epoch: a late restore of an earlier one is refused
        tick, rate_hz, load = self.mirror(j)
        msg = RsuRestore(run_id=self.run_id, incarnation=self.incarnation, epoch=self._attempts[j], tick=tick,
                         rate_hz=rate_hz, load_cycles=load)
        if not self.svc.request(self.keys.rsu_restore(j), msg, Ack, timeout=self.timeouts.rsu_restore_s,
                                replier=self.keys.rsu(j)):
            raise RemoteError(f"{self.keys.rsu_restore(j)}: no answer")
        self.epochs[j] = msg.epoch
        self.restores += 1

    # ---- the tick's calls -----------------------------------------------------------------------
    def rate_change(self, tick: int, server: int, rate_hz: float) -> None:
        key = self.keys.rsu_event(server)
        try:
            if self.svc.request(key, RsuEvent(epoch=self.epochs[server], tick=tick, rate_hz=rate_hz,
                                              reason=self.phase_name()), Ack, timeout=self.timeouts.rsu_s,
                                replier=self.keys.rsu(server)):
                return
            exc: Exception = RemoteError("no answer")
        except RemoteError as err:
            exc = err
        log.error("tick %d: RSU %d: rate change failed (%s)", tick, server, exc, extra={"rsu": server})
        self._restore_within(server, "a rate change failed")  # the mirror holds the new rate already

    def faulty(self, tick: int, server: int) -> None:
        """RSU `server` reported a computation time or backlog that is not the PT's mirror: counted, and its
        queue restored from the mirror (exact at the end of a tick's offloads)."""
        self.svc.rejects.reject(self.keys.rsu_offload(server), "offload reply: a computation time or the "
                                f"backlog is not the PT's (tick {tick})")
        self._restore_within(server, f"tick {tick}: its offload reply is not the PT's mirror")

    def offload(self, tick: int, tasks: dict[int, list[Offload]]) -> dict[int, ServerReply]:
        out = self._offload(tick, tasks)
        for j in sorted(set(tasks) - set(out)):  # each failed RSU once more, from its restored queue
            if self.svc.stop.is_set():
                raise Stopping(f"tick {tick}: an RSU did not answer while stopping")
            self._restore_within(j, f"tick {tick}'s offload failed")
            out.update(self._offload(tick, {j: tasks[j]}))
            if j not in out:
                raise RsuLost(f"tick {tick}: RSU {j} failed its offload again after its restore")
        return out

    def _offload(self, tick: int, tasks: dict[int, list[Offload]]) -> dict[int, ServerReply]:
        calls = {j: self.svc.start_request(self.keys.rsu_offload(j), OffloadRequest(epoch=self.epochs[j], tick=tick,
            tasks=[OffloadTask(vid=t.vid, task_id=t.task_id, demand_cycles=t.demand_cycles) for t in batch]),
            timeout=self.timeouts.rsu_s) for j, batch in tasks.items()}  # fmt: skip
        out = {}
        for j, replies in calls.items():
            key = self.keys.rsu_offload(j)
            try:
                for reply in self.svc.collect(key, replies, OffloadReply, replier=self.keys.rsu(j)):
                    if {r.task_id for r in reply.results} != {t.task_id for t in tasks[j]}:
                        self.svc.bad_reply(key, ProtoError("results are not this request's tasks"))
                    out[j] = ServerReply({r.task_id: r.compute_s for r in reply.results}, reply.load_cycles)
            except RemoteError as exc:
                log.error("tick %d: RSU %d: %s", tick, j, exc, extra={"rsu": j})
        return out
