"""vehicle_agent: a host process running one or more vehicle agents.

Keys in: host/<h>/assign (take a vehicle and its agent), host/<h>/release (hand it back with its state),
host/<h>/decide (this tick's tasks -> actions; local tasks run on the vehicle's own CPU queue),
host/<h>/outcome (latencies -> rewards -> one batched learning step), agent/<vid>/state (GET the agent
blob; GET with a blob sets it, validated and applied whole, or rejected with the agent unchanged).
Presence: liveliness token alive/host/<h>.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch

from proto import ProtoError, decode, decode_agent_blob, encode, encode_agent_blob
from proto.messages import (
    Ack,
    Assign,
    Clock,
    DecideReply,
    DecideRequest,
    Decision,
    OutcomeRequest,
    Release,
    Released,
)
from services.common import Service, add_common_args, fetch_run_info, query_payload, setup_logging
from twinloop import physics
from twinloop.agent import AgentPool, AgentStateError, RandomPolicy, build_states
from twinloop.engine import next_observations
from twinloop.scenario import Scenario

log = logging.getLogger("twinloop.vehicle")


@dataclass
class Vehicle:
    number: int
    rate: np.float64
    load: np.float64
    tick: int  # the local backlog is drained up to this tick
    version: int = 0  # bumped by every accepted agent-state set (a twin sync)


class VehicleHost:
    """The core-side state of a host: vehicles, their agents and pending transitions."""

    def __init__(self, sc: Scenario, policy: str, learning: bool, capacity: int):
        self.sc = sc
        self.learning = learning and policy == "d3qn"
        self.capacity = capacity
        self.vehicles: dict[str, Vehicle] = {}
        if policy == "d3qn":
            self.agents: AgentPool | RandomPolicy = AgentPool(sc.agent, sc.state_dim, sc.n_actions)
        else:
            self.agents = RandomPolicy(sc.random_policy.local_probability, sc.n_actions)
        self.pending: dict[int, tuple[int, np.ndarray, int, np.ndarray]] = {}  # task -> (slot, s, a, s')

    def check_tick(self, what: str, tick: int) -> None:
        """Before anything changes: a tick after the run's end is malformed (draining to it would never end)."""
        if tick > self.sc.last_tick:
            raise ProtoError(f"{what}: tick {tick} is after the run's last tick {self.sc.last_tick}")

    def drain(self, v: Vehicle, tick: int) -> None:
        for _ in range(v.tick, tick):  # once per tick, as the engine does
            v.load = physics.drain(v.load, v.rate, self.sc.step_s)
        v.tick = max(v.tick, tick)

    def assign(self, msg: Assign) -> Ack:
        self.check_tick("Assign", msg.tick)
        if msg.vid in self.vehicles:
            return Ack(ok=False, error=f"{msg.vid} is already here")
        if self.capacity and len(self.vehicles) >= self.capacity:
            return Ack(ok=False, error="full")
        state, version = None, 0
        if msg.agent_blob is not None:
            if not isinstance(self.agents, AgentPool):
                return Ack(ok=False, error="this run's policy has no agent state")
            _, version, state = decode_agent_blob(msg.agent_blob, self.agents.layout, expect_agent=msg.vid)
        try:  # validates the state and the stream before anything changes
            self.agents.add(msg.vid, msg.agent_seed, state, msg.stream)
        except AgentStateError as exc:
            raise ProtoError(f"Assign: agent state rejected: {exc}") from None
        # a moved agent keeps its weight version: it is the same agent on another host
        self.vehicles[msg.vid] = Vehicle(msg.number, np.float64(msg.rate_hz), np.float64(msg.load_cycles), msg.tick,
                                         version=version)
        return Ack(ok=True)

    def release(self, msg: Release) -> Released:
        self.check_tick("Release", msg.tick)
        v = self.vehicles.pop(msg.vid)
        self.drain(v, msg.tick)
        blob = None
        if isinstance(self.agents, AgentPool):
            blob = encode_agent_blob(msg.vid, v.version, self.agents.export_state(msg.vid), self.agents.layout)
        stream = self.agents.export_stream(msg.vid)  # the next host continues its draws where they stand
        self.agents.remove(msg.vid)
        return Released(vid=msg.vid, rate_hz=float(v.rate), load_cycles=float(v.load), agent_blob=blob,
                        stream=stream)

    def decide(self, req: DecideRequest) -> DecideReply:
        n_servers = self.sc.n_servers
        self.check_tick("DecideRequest", req.tick)
        if len(req.server_rate_hz) != n_servers or len(req.server_load_cycles) != n_servers:
            raise ProtoError(f"DecideRequest: expected {n_servers} server rates and loads")
        if len({t.vid for t in req.tasks}) != len(req.tasks):
            raise ProtoError("DecideRequest: a vehicle has at most one task per tick")
        for t in req.tasks:
            if t.vid not in self.vehicles:
                raise ProtoError(f"DecideRequest: vehicle {t.vid} is not on this host")
            if len(t.uplink_bps) != n_servers:
                raise ProtoError(f"DecideRequest: task {t.task_id} has {len(t.uplink_bps)} uplink rates")
        vs = [self.vehicles[t.vid] for t in req.tasks]
        for v in vs:
            self.drain(v, req.tick)
        demand = np.array([t.demand_cycles for t in req.tasks])
        states = build_states(
            self.sc.agent, np.array([v.rate for v in vs]), np.array([v.load for v in vs]),
            np.array([t.data_bits for t in req.tasks]), demand,
            np.array(req.server_load_cycles), np.array(req.server_rate_hz),
            np.array([t.uplink_bps for t in req.tasks]).reshape(len(vs), n_servers),
        )  # fmt: skip
        slots = np.array([self.agents.slot(t.vid) for t in req.tasks], dtype=np.int64)
        temps = None if req.temperature_override is None else np.full(len(vs), req.temperature_override)
        actions = self.agents.act(slots, states, temps)
        next_states = next_observations(self.sc.agent, states, actions, demand)
        decisions = []
        for i, (t, v) in enumerate(zip(req.tasks, vs, strict=True)):
            a = int(actions[i])
            local = None
            if a == 0:  # run on the vehicle's own CPU, behind its backlog
                local = float(physics.computation_delay(v.load, t.demand_cycles, v.rate))
                v.load = v.load + t.demand_cycles
            if self.learning:
                self.pending[t.task_id] = (int(slots[i]), states[i], a, next_states[i])
            decisions.append(Decision(vid=t.vid, task_id=t.task_id, action=a, local_compute_s=local))
        return DecideReply(decisions=decisions)

    def outcome(self, req: OutcomeRequest) -> Ack:
        # check every outcome before storing any: a rejected request changes nothing
        for o in req.outcomes:
            entry = self.pending.get(o.task_id)
            if entry is not None and entry[2] != o.action:
                raise ProtoError(f"outcome for task {o.task_id}: action {o.action} != decided {entry[2]}")
        if len({o.task_id for o in req.outcomes}) != len(req.outcomes):
            raise ProtoError("OutcomeRequest: a task appears twice")
        slots = []
        for o in req.outcomes:
            entry = self.pending.pop(o.task_id, None)
            if entry is None:
                continue  # vehicle moved or not learning: nothing to learn from
            slot, s, a, s2 = entry
            if o.vid in self.vehicles:
                self.agents.store(slot, s, a, -o.latency_s, s2)
                slots.append(slot)
        if self.learning and slots:
            self.agents.learn(np.array(slots, dtype=np.int64))
        return Ack(ok=True)

    def get_state(self, vid: str) -> bytes:
        return encode_agent_blob(vid, self.vehicles[vid].version, self.agents.export_state(vid), self.agents.layout)

    def set_state(self, vid: str, blob: bytes) -> Ack:
        """A twin sync: apply the blob whole (weights, plus optimizer/replay if it carries them) or reject it."""
        if not isinstance(self.agents, AgentPool):
            return Ack(ok=False, error="this run's policy has no agent state")
        _, _, state = decode_agent_blob(blob, self.agents.layout, expect_agent=vid)
        parts = {"weights"} | ({"optimizer"} if "adam_m" in state else set()) | ({"replay"} if "replay" in state else set())
        try:
            self.agents.import_state(vid, state, parts)  # validates first: all or nothing
        except AgentStateError as exc:
            raise ProtoError(f"agent state rejected: {exc}") from None
        v = self.vehicles[vid]
        v.version += 1
        return Ack(ok=True, version=v.version)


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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="vehicle_agent", description=__doc__)
    p.add_argument("--host-id", default=os.environ.get("TWINLOOP_HOST_ID") or f"{socket.gethostname()}-{os.getpid()}")
    p.add_argument("--capacity", type=int, default=int(os.environ.get("TWINLOOP_CAPACITY", "0")),
                   help="most vehicles this host takes (0: no limit; 1: one process per vehicle)")
    # a string default goes through type=float too, so a bad TWINLOOP_JOIN_AT is argparse's clear error
    p.add_argument("--join-at", type=float, default=os.environ.get("TWINLOOP_JOIN_AT") or None, metavar="T_S",
                   help="come up ready but offer itself to the PT only once the run's clock passes T_S simulated "
                        "seconds (a scripted scale-out)")
    add_common_args(p)
    args = p.parse_args(argv)
    setup_logging(args.log_level, f"host:{args.host_id}")
    torch.set_num_threads(1)

    svc = Service(f"host:{args.host_id}", args.connect, args.deployment)
    svc.install_signal_handlers()
    info = fetch_run_info(svc)
    host = VehicleHost(Scenario.model_validate(info.scenario), info.policy, info.learning, args.capacity)
    keys = svc.keys
    agent_queryables: dict[str, object] = {}

    def agent_state_handler(vid: str):
        def handle(q) -> bytes:
            if vid not in host.vehicles:
                raise ProtoError(f"{vid} is no longer on this host")
            if q.payload is None:
                return host.get_state(vid)
            return encode(host.set_state(vid, q.payload.to_bytes()))
        return handle

    def assign(q) -> bytes:
        msg = decode(query_payload(q), Assign)
        ack = host.assign(msg)
        if ack.ok:
            agent_queryables[msg.vid] = svc.declare(keys.agent_state(msg.vid), agent_state_handler(msg.vid))
        return encode(ack)

    def release(q) -> bytes:
        msg = decode(query_payload(q), Release)
        if msg.vid not in host.vehicles:
            raise ProtoError(f"{msg.vid} is not on this host")
        out = host.release(msg)
        qbl = agent_queryables.pop(msg.vid, None)
        if qbl is not None:
            qbl.undeclare()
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
    token = svc.session.liveliness().declare_token(keys.alive("host", args.host_id))
    log.info("host %s ready (capacity %s, policy %s)", args.host_id, args.capacity or "unlimited", info.policy)
    svc.ready()
    svc.stop.wait()
    # leave gracefully: drop the token so the PT re-homes our vehicles, and keep serving its release
    # requests (they carry every agent's state) until none is left or the PT itself is gone
    token.undeclare()
    deadline, pt_alive = time.monotonic() + 20.0, True
    while host.vehicles and time.monotonic() < deadline:
        pt_alive = any(r.ok for r in svc.session.liveliness().get(keys.alive("pt", "pt"), timeout=1))
        if not pt_alive:
            break
        time.sleep(0.1)
    if host.vehicles and pt_alive:
        log.warning("leaving with %d vehicle(s) not handed back", len(host.vehicles))
    elif host.vehicles:  # the whole stack is going down (or the PT died): nobody to hand them to
        log.info("the PT is gone: leaving with %d vehicle(s)", len(host.vehicles))
    for qbl in agent_queryables.values():
        qbl.undeclare()
    svc.close()
    return 0
