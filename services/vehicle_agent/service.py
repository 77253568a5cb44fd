"""vehicle_agent: a host process running one or more vehicle agents.

Keys in: host/<h>/assign (take a vehicle and its agent), host/<h>/release (hand it back with its state),
host/<h>/decide (this tick's tasks -> actions; local tasks run on the vehicle's own CPU queue),
host/<h>/outcome (latencies -> rewards -> one batched learning step), agent/<vid>/state (GET the agent
blob; GET with a blob sets it, validated and applied whole, or rejected with the agent unchanged).
Presence: liveliness token alive/host/<h>.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Container, Iterable
from typing import Any, ClassVar

import numpy as np
import torch
from pydantic import Field, NonNegativeFloat, PositiveFloat

from proto import ProtoError, decode, decode_agent_blob, encode, encode_agent_blob
from proto.messages import (
    Ack,
    Assign,
    Clock,
    DecideReply,
    DecideRequest,
    Decision,
    Learned,
    OutcomeRequest,
    Release,
    Released,
)
from services.common import Service, fetch_run_info, query_payload, setup_logging
from services.settings import ServiceSettings
from twinloop.host import AgentHost, LocalQueue
from twinloop.policies import AgentStateError, Policy
from twinloop.scenario import Scenario

log = logging.getLogger("twinloop.vehicle")
RELEASED_KEPT = 16  # the last releases, answered again if asked again (each holds an agent blob, ~1.8 MB)


class VehicleHost:
    """A core AgentHost behind the host's messages: each message is checked, turned into the core call, and
    the answer turned back into a message. Agent states travel as versioned blobs."""

    def __init__(self, sc: Scenario, policy: str, learning: bool, capacity: int, run_id: str):
        self.sc = sc
        self.core = AgentHost(sc, policy, learning, capacity)
        self.signature = self.core.policy_class.signature(sc)  # what every agent blob of this run carries
        self.versions: dict[str, int] = {}  # vid -> its weight version, bumped by every accepted twin sync
        self.run_id = run_id  # the PT's run whose vehicles this host holds
        self.incarnation = 0  # ... and which of its PT's incarnations (a resumed PT undoes an earlier one's ticks)
        self.epochs: dict[str, int] = {}  # vid -> the epoch of the copy held here
        self.fenced: dict[str, int] = {}  # vid -> the highest epoch released (or fenced): older Assigns are refused
        self.released: OrderedDict[tuple[str, int], Released] = OrderedDict()  # answers to repeat, newest last

    @property
    def vehicles(self) -> dict[str, LocalQueue]:
        return self.core.queues

    @property
    def agents(self) -> Policy:
        return self.core.policy

    def assign(self, msg: Assign) -> Ack:
        """Take a vehicle. An Assign of another run (a restarted PT started a new one: the old run is over), or of a
        later incarnation of this run (its PT resumed from a checkpoint: the ticks since are undone), first drops
        every vehicle held, so the new placements are never "already here"."""
        self.core.check_tick("Assign", msg.tick)
        if msg.run_id == self.run_id and msg.incarnation < self.incarnation:
            return Ack(ok=False, error=f"incarnation {msg.incarnation} of run {msg.run_id} is over "
                                       f"(this host serves incarnation {self.incarnation})")
        if (msg.run_id, msg.incarnation) != (self.run_id, self.incarnation):
            dropped = self.core.drop_all()
            self.versions.clear()
            self.epochs.clear()
            self.fenced.clear()
            self.released.clear()
            log.warning("run %s, incarnation %d (was %s, %d): dropped the %d vehicle(s) held", msg.run_id,
                        msg.incarnation, self.run_id, self.incarnation, len(dropped))
            self.run_id, self.incarnation = msg.run_id, msg.incarnation
        if msg.epoch <= self.fenced.get(msg.vid, 0):  # late: the PT gave up on this copy and released it
            return Ack(ok=False, error=f"{msg.vid}: epoch {msg.epoch} was released already")
        if msg.vid in self.core:
            return Ack(ok=False, error=f"{msg.vid} is already here")
        if self.core.full:
            return Ack(ok=False, error="full")
        state, version = None, 0
        if msg.agent_blob is not None:
            if not self.core.policy.learns:
                return Ack(ok=False, error="this run's policy has no agent state")
            _, version, state = decode_agent_blob(msg.agent_blob, self.signature, expect_agent=msg.vid)
        try:  # validates the state and the stream before anything changes
            self.core.add(msg.vid, msg.agent_seed, msg.rate_hz, msg.load_cycles, msg.tick, state, msg.stream)
        except AgentStateError as exc:
            raise ProtoError(f"Assign: agent state rejected: {exc}") from None
        self.versions[msg.vid] = version  # a moved agent keeps its weight version: it is the same agent
        self.epochs[msg.vid] = msg.epoch
        return Ack(ok=True)

    def release(self, msg: Release) -> Released:
        """Hand back the copy of msg.epoch with its state. A repeat (its answer was late or lost) gets the same
        answer; a release of a copy not held here fences it: its Assign, should it still come, is refused."""
        if msg.keep:
            return self._copy(msg)
        if (answer := self.released.get((msg.vid, msg.epoch))) is not None:
            return answer
        self.fenced[msg.vid] = max(self.fenced.get(msg.vid, 0), msg.epoch)
        if self.epochs.get(msg.vid) != msg.epoch:
            raise ProtoError(f"{msg.vid} (epoch {msg.epoch}) is not on this host")
        gone = self.core.remove(msg.vid, msg.tick)
        version = self.versions.pop(msg.vid)
        del self.epochs[msg.vid]
        blob = None if gone.state is None else encode_agent_blob(msg.vid, version, gone.state)
        answer = Released(vid=msg.vid, rate_hz=gone.rate_hz, load_cycles=gone.load_cycles, agent_blob=blob,
                          stream=gone.stream)
        self.released[(msg.vid, msg.epoch)] = answer
        while len(self.released) > RELEASED_KEPT:
            self.released.popitem(last=False)
        return answer

    def _copy(self, msg: Release) -> Released:
        """The PT's checkpoint of the copy of msg.epoch: its state as a release would hand it back; it stays."""
        if self.epochs.get(msg.vid) != msg.epoch:
            raise ProtoError(f"{msg.vid} (epoch {msg.epoch}) is not on this host")
        copy = self.core.copy(msg.vid, msg.tick)
        blob = None if copy.state is None else encode_agent_blob(msg.vid, self.versions[msg.vid], copy.state)
        return Released(vid=msg.vid, rate_hz=copy.rate_hz, load_cycles=copy.load_cycles, agent_blob=blob,
                        stream=copy.stream)

    def decide(self, req: DecideRequest) -> DecideReply:
        n, n_servers = len(req.tasks), self.sc.n_servers
        if any(len(t.uplink_bps) != n_servers for t in req.tasks):
            raise ProtoError(f"DecideRequest: every task needs {n_servers} uplink rates")
        out = self.core.decide(
            req.tick, [t.vid for t in req.tasks], np.array([t.task_id for t in req.tasks], dtype=np.int64),
            np.array([t.demand_cycles for t in req.tasks]), np.array([t.data_bits for t in req.tasks]),
            np.array(req.server_rate_hz), np.array(req.server_load_cycles),
            np.array([t.uplink_bps for t in req.tasks]).reshape(n, n_servers), req.temperature_override,
        )  # fmt: skip
        return DecideReply(decisions=[
            Decision(vid=t.vid, task_id=t.task_id, action=int(a), local_compute_s=None if a else float(local))
            for t, a, local in zip(req.tasks, out.actions, out.local_compute_s, strict=True)])  # fmt: skip

    def outcome(self, req: OutcomeRequest) -> Learned:
        o = req.outcomes
        step = self.core.outcome([x.vid for x in o], [x.task_id for x in o], [x.action for x in o],
                                 [x.latency_s for x in o])
        return Learned(updates=step.updates, sums=step.sums, outcomes=step.outcomes, reward_sum=step.reward_sum)

    def get_state(self, vid: str) -> bytes:
        if not self.core.policy.learns:
            raise ProtoError("this run's policy has no agent state")
        return encode_agent_blob(vid, self.versions[vid], self.core.policy.export_state(vid))

    def set_state(self, vid: str, blob: bytes) -> Ack:
        """A twin sync: apply what the blob carries whole (its policy's `apply_sync`) or reject it."""
        if not self.core.policy.learns:
            return Ack(ok=False, error="this run's policy has no agent state")
        _, _, state = decode_agent_blob(blob, self.signature, expect_agent=vid)
        try:
            self.core.policy.apply_sync(vid, state)  # validates first: all or nothing
        except AgentStateError as exc:
            raise ProtoError(f"agent state rejected: {exc}") from None
        self.versions[vid] += 1
        return Ack(ok=True, version=self.versions[vid])


class AgentQueryables:
    """The agent/<vid>/state queryable of each vehicle on this host. A release (the worker thread) and the host
    leaving (the main thread, which may see the last vehicle gone before the release has answered) both drop
    them: each is undeclared once, under a lock, so neither finds it undeclared under its hands (an error
    there would fail the release, and lose the agent's state the host has already let go)."""

    def __init__(self, declare: Callable[[str], Any]):
        self._declare = declare  # vid -> its queryable
        self._by_vid: dict[str, Any] = {}
        self._lock = threading.Lock()

    def add(self, vid: str) -> None:
        with self._lock:
            self._by_vid[vid] = self._declare(vid)

    def drop(self, vids: Iterable[str]) -> None:
        with self._lock:
            gone = [self._by_vid.pop(v) for v in vids if v in self._by_vid]
        for queryable in gone:
            queryable.undeclare()

    def drop_all_but(self, kept: Container[str]) -> None:
        """Drop every vehicle's queryable that `kept` does not hold (the vehicles an Assign's new run dropped)."""
        with self._lock:
            gone = [v for v in self._by_vid if v not in kept]
        self.drop(gone)

    def close(self) -> None:
        self.drop_all_but(())


def wait_for_clock(svc: Service, t_s: float) -> None:
    """Block until the PT's clock reaches t_s (or we are stopped); the callback only sets an event."""
    reached = threading.Event()

    def on_clock(sample) -> None:
        try:
            if decode(sample.payload.to_bytes(), Clock).t >= t_s:
                reached.set()
        except ProtoError as exc:
            svc.rejects.reject(svc.keys.pt_clock, str(exc))

    sub = svc.session.declare_subscriber(svc.keys.pt_clock, on_clock)
    log.info("waiting for the clock to pass t=%g s before joining", t_s)
    while not reached.wait(0.1) and not svc.stop.is_set():
        pass
    sub.undeclare()


def default_host_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


class HostSettings(ServiceSettings):
    """A vehicle host's settings (services.settings: each a flag and a TWINLOOP_ variable)."""

    prog: ClassVar[str] = "vehicle_agent"

    host_id: str = Field(default_factory=default_host_id, pattern=r"^[A-Za-z0-9_.-]+$")
    """this host's name, one key chunk (default: hostname-pid)"""
    capacity: int = Field(0, ge=0)
    """most vehicles this host takes (0: no limit; 1: one process per vehicle)"""
    join_at: NonNegativeFloat | None = None
    """come up ready but offer itself to the PT only once the run's clock passes this many simulated seconds (a
    scripted scale-out)"""
    hand_back_s: PositiveFloat = 20.0
    """on SIGTERM, wait for the PT to take every vehicle back, at most this long after the last one it took"""
    pt_probe_s: PositiveFloat = 1.0
    """leaving: one liveliness look for the PT"""


def main(argv: list[str] | None = None) -> int:
    args = HostSettings.parse(argv)
    setup_logging(args.log, f"host:{args.host_id}", args.log_format)
    torch.set_num_threads(1)

    svc = Service.of(f"host:{args.host_id}", args)
    svc.install_signal_handlers()
    info = fetch_run_info(svc)
    host = VehicleHost(Scenario.model_validate(info.scenario), info.policy, info.learning, args.capacity, info.run_id)
    keys = svc.keys

    def agent_state_handler(vid: str):
        def handle(q) -> bytes:
            if vid not in host.vehicles:
                raise ProtoError(f"{vid} is no longer on this host")
            if q.payload is None:
                return host.get_state(vid)
            return encode(host.set_state(vid, q.payload.to_bytes()))
        return handle

    agent_queryables = AgentQueryables(lambda vid: svc.declare(keys.agent_state(vid), agent_state_handler(vid)))
    leaving = threading.Lock()  # an Assign is taken whole before the host looks whether it may leave

    def assign(q) -> bytes:
        msg = decode(query_payload(q), Assign)
        with leaving:
            if svc.stop.is_set():  # leaving: "full", so the PT offers the vehicle to another host
                return encode(Ack(ok=False, error="full: this host is leaving"))
            ack = host.assign(msg)
        agent_queryables.drop_all_but(host.vehicles)  # dropped with an old run
        if ack.ok:
            agent_queryables.add(msg.vid)
        return encode(ack)

    def release(q) -> bytes:
        msg = decode(query_payload(q), Release)
        out = host.release(msg)
        if msg.vid not in host.vehicles:
            agent_queryables.drop([msg.vid])
        return encode(out)

    svc.serve(keys.host_assign(args.host_id), assign)
    svc.serve(keys.host_release(args.host_id), release)
    svc.serve(keys.host_decide(args.host_id), lambda q: encode(host.decide(decode(query_payload(q), DecideRequest))))
    svc.serve(keys.host_outcome(args.host_id), lambda q: encode(host.outcome(decode(query_payload(q), OutcomeRequest))))
    if args.join_at is not None:
        wait_for_clock(svc, args.join_at)
        if svc.stop.is_set():  # stopped before its time came: it never joined, so there is nothing to hand back
            svc.close()
            return 0
    svc.claim("host", args.host_id)
    token = svc.session.liveliness().declare_token(keys.alive("host", args.host_id))
    log.info("host %s ready (capacity %s, policy %s)", args.host_id, args.capacity or "unlimited", info.policy)
    svc.ready()
    svc.stop.wait()
    # leave gracefully: drop the token so the PT re-homes our vehicles, and keep serving its release
    # requests (they carry every agent's state) until none is left or the PT itself is gone
    token.undeclare()
    with leaving:  # an Assign that came before the stop is held now, or was refused: none comes after this
        pass
    # the PT takes every leaving host's agents back before it places them; while it keeps taking ours, wait on
    # (the container's grace period bounds it): hand_back_s counts from the last vehicle taken
    deadline, pt_alive, held = time.monotonic() + args.hand_back_s, True, len(host.vehicles)
    while host.vehicles and time.monotonic() < deadline:
        pt_alive = any(r.ok for r in svc.session.liveliness().get(keys.alive("pt", "pt"), timeout=args.pt_probe_s))
        if not pt_alive:
            break
        if len(host.vehicles) < held:
            deadline, held = time.monotonic() + args.hand_back_s, len(host.vehicles)
        time.sleep(0.1)
    if host.vehicles and pt_alive:
        log.warning("leaving with %d vehicle(s) not handed back", len(host.vehicles))
    elif host.vehicles:  # the whole stack is going down (or the PT died): nobody to hand them to
        log.info("the PT is gone: leaving with %d vehicle(s)", len(host.vehicles))
    agent_queryables.close()
    svc.close()  # answers what the worker holds first: the last release's reply goes out
    return 0
