"""pt_simulator: the physical world and its clock (the core's World: SUMO, channel, tasks, phases).

Each tick: advance the world (vehicles join and leave through host/<h>/assign and release; rate changes go
to rsu/<j>/event); if tasks are due, read every RSU's (f_j, L_j) at this tick (rsu/*/status), send each
host its vehicles' tasks (host/<h>/decide), send each RSU its offloads in vehicle order (rsu/<j>/offload),
add the upload time, return the latencies (host/<h>/outcome), publish metrics/tasks and pt/clock.

Clocks: `lockstep` (a tick advances once every reply of the previous one is in: deterministic, as fast
as the machine allows) and `realtime` (ticks paced to the wall clock at --speed; a decision that misses
its tick's deadline is counted as late and still applied: no task is dropped).
Holds (pt/control hold_at) stop the clock before a tick's tasks, where the twin's snapshot is consistent.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import zenoh

from proto import ProtoError, decode, decode_agent_blob, encode, encode_agent_blob
from proto.messages import (
    Ack,
    Assign,
    Clock,
    Control,
    ControlReply,
    DecideReply,
    DecideRequest,
    Done,
    Held,
    OffloadReply,
    OffloadRequest,
    OffloadTask,
    Outcome,
    OutcomeRequest,
    PhaseAnnouncement,
    Release,
    Released,
    RsuEvent,
    RsuStatus,
    RsuStatusRequest,
    RunInfo,
    TaskIn,
    TaskMetric,
    TickMetrics,
    VehicleState,
    WorldSnapshot,
)
from services.common import (
    REJECTED,
    Rejected,
    RemoteError,
    Service,
    add_common_args,
    query_payload,
    setup_logging,
)
from twinloop import physics
from twinloop.layout import Layout
from twinloop.scenario import load_scenario
from twinloop.world import STREAM_AGENT, World, stream_seed

log = logging.getLogger("twinloop.pt")


class PhysicalTwin:
    """The PT's loop around a core World; hosts and RSUs are reached over Zenoh."""

    def __init__(self, svc: Service, info: RunInfo, world: World, min_hosts: int, preset: dict | None):
        self.svc, self.info, self.world, self.keys = svc, info, world, svc.keys
        self.sc = world.sc
        self.n_servers = self.sc.n_servers
        self.min_hosts = min_hosts
        self.preset = preset or {}  # vid -> agent state (Offline)
        self.host_of: dict[str, str] = {}
        self.hosts: list[str] = []  # live hosts, sorted
        self.host_events: queue.Queue = queue.Queue()
        self.control: queue.Queue = queue.Queue()
        self.holds: list[tuple[float, str]] = []  # (time, reason), sorted
        self.held = False
        self.done = False
        self.temperature: float | None = info.temperature_override
        self.late_decisions = 0
        self.lost_states = 0
        self.restored_states = 0
        self.departed: dict[str, bytes] = {}
        # periodic agent backups: what a killed host's vehicles restart from (0 = off)
        self.backup_every_s = 0.0
        self.backups: dict[str, bytes] = {}  # vid -> its agent blob at the last backup
        self._next_backup_t = 0.0
        self._backup_thread: threading.Thread | None = None
        self._backups_logged = False
        self.rsu_status = "mirror"
        self.rsu_resyncs = 0
        self.clock_pub = svc.publisher(self.keys.pt_clock)
        self.metrics_pub = svc.publisher(self.keys.metrics_tasks)
        self.held_pub = svc.publisher(self.keys.pt_held)
        self.world.on_join.append(self._join)
        self.world.on_leave.append(self._leave)
        self._rate_before = world.server_rate.copy()
        self._phase_seen = -1
        self._rebalance_due = False  # a host joined during a hold
        self.timeout = 60.0
        self.host_timeout = 15.0  # a host silent this long on a tick's request has failed
        self.timings: list[tuple[int, int, float, float, float, float]] = []  # tick, tasks, status/decide/offload/outcome ms

    # ---- hosts --------------------------------------------------------------------------------
    def on_host_token(self, sample: zenoh.Sample) -> None:  # Zenoh callback: only enqueue
        host = str(sample.key_expr).rsplit("/", 1)[-1]
        self.host_events.put((host, sample.kind == zenoh.SampleKind.PUT))

    def _host_changes(self, rebalance: bool = True) -> None:
        """Apply every pending join/leave first, then move vehicles: when several hosts leave at once
        (a scale-down), none of them is chosen as the new home of another's vehicles. rebalance=False (in
        a hold, while the twin may be reading or writing agents by vehicle key) takes a leaving host's
        vehicles back, so none is lost, but leaves a new host's share for after the hold."""
        joined, left = self._rebalance_due, []
        while True:
            try:
                host, alive = self.host_events.get_nowait()
            except queue.Empty:
                break
            if alive and host not in self.hosts:
                self.hosts = sorted([*self.hosts, host])
                joined = True
                log.info("host %s joined (%d hosts)", host, len(self.hosts))
            elif not alive and host in self.hosts:
                self.hosts = [h for h in self.hosts if h != host]
                left.append(host)
                log.info("host %s left (%d hosts)", host, len(self.hosts))
        for host in left:
            self._rehome(host)
        self._rebalance_due = joined and not rebalance
        if joined and rebalance:
            self._rebalance()

    def _load(self) -> dict[str, int]:
        counts = dict.fromkeys(self.hosts, 0)
        for h in self.host_of.values():
            if h in counts:
                counts[h] += 1
        return counts

    def _wait_for_hosts(self, n: int) -> None:
        deadline = time.monotonic() + self.timeout * 5
        while len(self.hosts) < n:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no vehicle host came up (need {n})")
            time.sleep(0.05)
            self._host_changes(rebalance=False)  # placing a vehicle: no moves nested in it

    def _place(self, vid: str, assign: Assign) -> bool:
        """Give a vehicle to the least-loaded live host that accepts it; False when every host rejected the
        Assign itself (its agent blob does not validate), so no host ever will."""
        while True:
            self._wait_for_hosts(1)
            rejected = 0
            for host in sorted(self.hosts, key=lambda h: (self._load()[h], h)):
                try:
                    ack = self.svc.request(self.keys.host_assign(host), assign, Ack, timeout=self.host_timeout)
                except RemoteError as exc:
                    log.warning("assign %s to %s failed: %s", vid, host, exc)
                    rejected += isinstance(exc, Rejected)
                    continue
                if ack and ack[0].ok:
                    self.host_of[vid] = host
                    return True
            if rejected == len(self.hosts):
                return False
            time.sleep(0.2)  # every host is full: wait for one more
            self._host_changes(rebalance=False)

    def _home(self, vid: str, blob: bytes | None, rate_hz: float | None = None, load_cycles: float | None = None,
              stream: list[int] | None = None) -> None:
        """Place a vehicle on a live host with this agent (None: a fresh one from its seeded stream); its
        CPU rate and backlog default to the PT's mirror of the vehicle. A moved vehicle brings its random
        stream, so where it runs never changes what it draws."""
        fleet = self.world.fleet
        k = fleet.ids.index(vid)
        number = int(fleet.number[k])
        assign = Assign(vid=vid, number=number, tick=self.world.tick,
                        rate_hz=float(fleet.rate[k]) if rate_hz is None else rate_hz,
                        load_cycles=float(fleet.load[k]) if load_cycles is None else load_cycles,
                        agent_seed=stream_seed(self.world.seed, STREAM_AGENT, number), agent_blob=blob,
                        stream=stream)
        if self._place(vid, assign):
            return
        if blob is None:
            raise RuntimeError(f"every host rejected the Assign of {vid} (see the hosts' logs)")
        # an agent state no host accepts (say, weights gone non-finite): counted and logged, never a hang
        self.lost_states += 1
        log.error("every host rejected the agent state of %s: it restarts with a fresh agent", vid)
        if not self._place(vid, assign.model_copy(update={"agent_blob": None, "stream": None})):
            raise RuntimeError(f"every host rejected the Assign of {vid} (see the hosts' logs)")

    def _join(self, vid: str, number: int, state) -> None:
        blob = None
        if vid in self.preset:
            blob = encode_agent_blob(vid, 0, self.preset[vid], Layout.of(self.sc))
        self._home(vid, blob)

    def _leave(self, vid: str) -> None:
        self.backups.pop(vid, None)
        host = self.host_of.pop(vid, None)
        if host is not None:
            try:
                rel = self.svc.request(self.keys.host_release(host), Release(vid=vid, tick=self.world.tick),
                                       Released, timeout=self.host_timeout)
                if rel and rel[0].agent_blob is not None:
                    self.departed[vid] = rel[0].agent_blob  # its last state, for the end-of-run checkpoint
            except RemoteError as exc:
                log.warning("release of %s from %s failed: %s", vid, host, exc)

    def save_agents(self, path: str) -> None:
        """Every vehicle's last agent state (present ones fetched now) as a checkpoint file (Offline)."""
        from proto import decode_agent_blob
        from twinloop.checkpoint import save_agents

        sc = self.sc
        layout = Layout.of(sc)
        blobs = dict(self.departed)
        for vid in self.host_of:
            got = self.svc.request(self.keys.agent_state(vid), None, None, timeout=self.timeout)
            if got:
                blobs[vid] = got[0]
        agents = {vid: decode_agent_blob(b, layout)[2] for vid, b in blobs.items()}
        save_agents(path, agents, {"scenario": sc.name, "seed": self.world.seed, "time_s": self.world.t})
        log.info("saved %d agents to %s", len(agents), path)

    def _move(self, vid: str, src: str) -> bool:
        """Release from src (with its state) and place on another host. False if src is unreachable."""
        try:
            rel = self.svc.request(self.keys.host_release(src), Release(vid=vid, tick=self.world.tick), Released,
                                   timeout=5.0)
        except RemoteError:
            rel = []
        if not rel:
            return False
        r = rel[0]
        del self.host_of[vid]
        self._home(vid, r.agent_blob, r.rate_hz, r.load_cycles, r.stream)
        return True

    def _rebalance(self) -> None:
        """A new host takes vehicles from the busiest ones until loads differ by at most one."""
        moved = 0
        while True:
            load = self._load()
            if not load:
                break
            busiest = max(load, key=lambda h: (load[h], h))
            idlest = min(load, key=lambda h: (load[h], h))
            if load[busiest] - load[idlest] <= 1:
                break
            vid = max(v for v, h in self.host_of.items() if h == busiest)
            if not self._move(vid, busiest):
                break
            moved += 1
        if moved:
            log.info("rebalanced at tick %d: moved %d vehicle(s) over %d hosts", self.world.tick, moved, len(self.hosts))

    def _rehome(self, gone: str, answering: bool = True) -> None:
        """A host left: take its vehicles back and place them on the other hosts. A host leaving gracefully
        (SIGTERM) still answers: every release is sent at once, so it hands its agents back in one go and
        may exit. A host that does not answer (killed) loses its agents: each restarts from its last
        periodic backup, or fresh when there is none."""
        vids = sorted(v for v, h in self.host_of.items() if h == gone)
        released: dict[str, Released] = {}
        if answering and vids:
            key = self.keys.host_release(gone)
            calls = {vid: self.svc.start_request(key, Release(vid=vid, tick=self.world.tick), timeout=5.0)
                     for vid in vids}
            for vid, replies in calls.items():
                try:
                    got = self.svc.collect(key, replies, Released)
                except RemoteError as exc:
                    log.warning("release of %s from %s failed: %s", vid, gone, exc)
                    got = []
                if got:
                    released[vid] = got[0]
        for vid in vids:
            del self.host_of[vid]
            if vid in released:
                r = released[vid]
                self._home(vid, r.agent_blob, r.rate_hz, r.load_cycles, r.stream)
                continue
            blob = self.backups.get(vid)
            if blob is None:
                self.lost_states += 1
                log.warning("host %s is gone: %s restarts with a fresh agent (no backup)", gone, vid)
            else:
                self.restored_states += 1
                log.warning("host %s is gone: %s restarts from its last backup", gone, vid)
            self._home(vid, blob)
        if released:
            log.info("host %s handed back %d vehicle(s) with their agents", gone, len(released))

    def _maybe_backup(self) -> None:
        """Every backup_every_s simulated seconds, fetch every present agent's state in the background (the
        hosts answer between their tick messages, so each blob is one consistent agent)."""
        if self.backup_every_s <= 0 or self.world.t < self._next_backup_t:
            return
        if self._backup_thread is not None and self._backup_thread.is_alive():
            return  # the previous one is still arriving
        self._next_backup_t = self.world.t + self.backup_every_s
        # a short timeout: a vehicle moved while the query is out never answers it, and the next backup
        # must not wait for that
        replies = self.svc.start_request(self.keys.agent_state_all, None, timeout=10.0)

        layout = Layout.of(self.sc)

        def collect() -> None:
            got = 0
            for reply in replies:
                if reply.ok is None:
                    continue
                key = str(reply.ok.key_expr)
                vid = key.split("/")[-2]
                blob = reply.ok.payload.to_bytes()
                try:  # a blob that would not restore must not replace the last good one
                    decode_agent_blob(blob, layout, expect_agent=vid)
                except ProtoError as exc:
                    self.svc.rejects.reject(key, f"backup: {exc}")
                    continue
                if vid in self.host_of:  # not one that left the world while the backup was out
                    self.backups[vid] = blob
                got += 1
            log.log(logging.INFO if not self._backups_logged else logging.DEBUG, "backup: %d agent states", got)
            self._backups_logged = True

        self._backup_thread = threading.Thread(target=collect, name="backup", daemon=True)
        self._backup_thread.start()

    # ---- control ------------------------------------------------------------------------------
    def on_control(self, query: zenoh.Query) -> None:  # Zenoh callback: only enqueue
        self.control.put(query)

    def _status(self, ok: bool = True, error: str = "") -> ControlReply:
        w = self.world
        return ControlReply(ok=ok, tick=w.tick, t=w.t, held=self.held, done=self.done, phase=max(w.phase, 0),
                            holds=[t for t, _ in self.holds], vehicles=dict(self.host_of), hosts=list(self.hosts),
                            late_decisions=self.late_decisions, lost_states=self.lost_states,
                            restored_states=self.restored_states, error=error)

    def _handle_controls(self) -> bool:
        """Answer queued control and snapshot queries; returns True when asked to resume."""
        resumed = False
        while True:
            try:
                query = self.control.get_nowait()
            except queue.Empty:
                return resumed
            try:
                if str(query.key_expr) == self.keys.pt_snapshot:
                    query.reply(query.key_expr, encode(self._snapshot()))
                    continue
                msg = decode(query_payload(query), Control)
                if msg.op == "hold_at":
                    if msg.t is None:
                        raise ValueError("hold_at needs t")
                    self.holds = sorted([*self.holds, (msg.t, msg.reason)])
                elif msg.op == "resume":
                    resumed = True
                elif msg.op == "stop":
                    self.svc.stop.set()
                    resumed = True
                elif msg.op == "set_temperature":
                    if msg.value is None:
                        raise ValueError("set_temperature needs value")
                    self.temperature = msg.value
                query.reply(query.key_expr, encode(self._status()))
            except Exception as exc:
                self.svc.rejects.reject(str(query.key_expr), str(exc))
                query.reply_err(f"{REJECTED}{exc}".encode())
            finally:
                query.drop()

    def _hold(self, reason: str) -> None:
        self.held = True
        self.held_pub.put(encode(Held(tick=self.world.tick, t=self.world.t, reason=reason)))
        while not self.svc.stop.is_set():
            if self._handle_controls():
                break
            self._host_changes(rebalance=False)
            time.sleep(0.002)
        self.held = False

    def _snapshot(self) -> WorldSnapshot:
        s = self.world.snapshot()
        return WorldSnapshot(
            time_s=s.time_s, tick=self.world.tick, phase=s.phase, server_xy=s.server_xy.tolist(),
            server_rate_hz=s.server_rate_hz.tolist(), server_load_cycles=s.server_load_cycles.tolist(),
            vehicles=[VehicleState(**v.__dict__) for v in s.vehicles], arrival_mean_s=s.arrival_mean_s,
            weights=s.weights, demand_multiplier=s.demand_multiplier, data_multiplier=s.data_multiplier,
            speed_factor=s.speed_factor,
        )  # fmt: skip

    # ---- one tick ---------------------------------------------------------------------------------
    def _decide(self, due, uplink: np.ndarray, which, request: dict) -> dict[int, object]:
        """Ask the hosts of tasks `which` (indices into due) for their decisions, one query per host."""
        by_host: dict[str, list[int]] = defaultdict(list)
        for i in which:
            by_host[self.host_of[due.vids[i]]].append(i)
        calls = {h: self.svc.start_request(self.keys.host_decide(h), DecideRequest(**request, tasks=[
            TaskIn(vid=due.vids[i], task_id=int(due.task_ids[i]), data_bits=float(due.data[i]),
                   demand_cycles=float(due.demand[i]), uplink_bps=uplink[i].tolist()) for i in idx]),
            timeout=self.host_timeout) for h, idx in by_host.items()}  # fmt: skip
        decisions = {}
        for h, replies in calls.items():
            key = self.keys.host_decide(h)
            try:
                for reply in self.svc.collect(key, replies, DecideReply):
                    self._check_decisions(key, reply, [int(due.task_ids[i]) for i in by_host[h]])
                    decisions.update({d.task_id: d for d in reply.decisions})
            except RemoteError as exc:
                log.warning("host %s: decide failed: %s", h, exc)
        return decisions

    def _check_decisions(self, key: str, reply: DecideReply, task_ids: list[int]) -> None:
        """A reply applies whole or not at all: exactly the tasks asked, each a valid action."""
        if sorted(d.task_id for d in reply.decisions) != sorted(task_ids):
            self.svc.bad_reply(key, ProtoError("decisions are not this request's tasks"))
        for d in reply.decisions:
            if d.action > self.n_servers or (d.action == 0) != (d.local_compute_s is not None):
                self.svc.bad_reply(key, ProtoError(f"task {d.task_id}: action {d.action} with local time "
                                                   f"{d.local_compute_s}"))

    def _host_failed(self, host: str) -> None:
        if host in self.hosts:
            self.hosts = [h for h in self.hosts if h != host]
        # a host that is only stalled must not keep serving these vehicles when it wakes up (two copies of
        # an agent on the bus): it finds their releases queued. Nobody waits for the answers.
        for vid in sorted(v for v, h in self.host_of.items() if h == host):
            self.svc.start_request(self.keys.host_release(host), Release(vid=vid, tick=self.world.tick),
                                   timeout=self.host_timeout)
        self._rehome(host, answering=False)

    def _announce_changes(self) -> None:
        w = self.world
        if w.phase != self._phase_seen:
            self._phase_seen = w.phase
            self.svc.session.put(self.keys.pt_phase, encode(PhaseAnnouncement(
                phase=w.phase, name=self.sc.phases[w.phase].name, t=w.t)))
        changed = np.flatnonzero(w.server_rate != self._rate_before)
        if len(changed):
            # the engine applies a phase's rates before this tick's drain: the RSUs do the same
            pending = [(j, self.svc.start_request(self.keys.rsu_event(int(j)), RsuEvent(
                tick=w.tick, rate_hz=float(w.server_rate[j]), reason=self.sc.phases[w.phase].name)))
                for j in changed]  # fmt: skip
            for j, replies in pending:
                self.svc.collect(self.keys.rsu_event(int(j)), replies, Ack)
            self._rate_before = w.server_rate.copy()

    def tick(self) -> None:
        w, keys, svc = self.world, self.keys, self.svc
        w.advance()  # joins/leaves happen in here (blocking requests to the hosts)
        self._announce_changes()
        due_holds = [h for h in self.holds if w.t >= h[0] - 1e-9]
        if due_holds:  # every hold due at this tick boundary, at once
            self.holds = self.holds[len(due_holds):]
            self._hold("; ".join(r for _, r in due_holds))
        self._host_changes()
        due = w.draw_tasks()
        metrics: list[TaskMetric] = []
        if len(due):
            t0 = time.perf_counter()
            if self.rsu_status == "query":  # ask every RSU (16 processes to wake up)
                status = svc.request(keys.rsu_status_all, RsuStatusRequest(tick=w.tick), RsuStatus,
                                     timeout=self.timeout)
                if len(status) != self.n_servers:
                    raise RuntimeError(f"tick {w.tick}: {len(status)}/{self.n_servers} RSUs answered")
                status.sort(key=lambda s: s.server)
                server_rate = [s.rate_hz for s in status]
                server_load = [s.load_cycles for s in status]
            else:  # the World's queues mirror the RSUs exactly (same drain, every offload); checked below
                server_rate, server_load = w.server_rate.tolist(), w.server_load.tolist()
            uplink = w.uplink(due.xy)
            t1 = time.perf_counter()
            deadline = time.monotonic() + (self.sc.step_s / self.info.speed if self.info.clock == "realtime" else 1e9)
            request = dict(tick=w.tick, t=w.t, server_rate_hz=server_rate, server_load_cycles=server_load,
                           temperature_override=self.temperature)
            decisions = self._decide(due, uplink, range(len(due)), request)
            if len(decisions) != len(due):
                # a host that does not answer has failed (killed, or cut off): its vehicles restart elsewhere
                # from their backups, and this tick's tasks of those vehicles are decided there
                lost = [i for i in range(len(due)) if int(due.task_ids[i]) not in decisions]
                for host in sorted({self.host_of[due.vids[i]] for i in lost}):
                    if self.svc.stop.is_set():
                        raise _Stopping(f"tick {w.tick}: host {host} gone while stopping")
                    log.warning("host %s did not answer tick %d: treating it as failed", host, w.tick)
                    self._host_failed(host)
                decisions.update(self._decide(due, uplink, lost, request))
            t2 = time.perf_counter()
            if time.monotonic() > deadline:
                self.late_decisions += 1
            if len(decisions) != len(due):
                self._missing(f"tick {w.tick}: {len(decisions)}/{len(due)} decisions")

            # offloads go to each RSU in vehicle order; local tasks already ran on their vehicles
            offloads: dict[int, list[OffloadTask]] = defaultdict(list)
            latency = np.zeros(len(due))
            actions = np.zeros(len(due), dtype=np.int64)
            for i in range(len(due)):
                d = decisions[int(due.task_ids[i])]
                actions[i] = d.action
                if d.action == 0:
                    latency[i] = d.local_compute_s
                    w.fleet.load[due.index[i]] += due.demand[i]  # mirror of the vehicle's queue (for Phi)
                else:  # 1..n_servers (checked on arrival)
                    offloads[d.action - 1].append(OffloadTask(vid=due.vids[i], task_id=int(due.task_ids[i]),
                                                              demand_cycles=float(due.demand[i])))
            calls = {j: svc.start_request(keys.rsu_offload(j), OffloadRequest(tick=w.tick, tasks=tasks),
                                          timeout=self.timeout) for j, tasks in offloads.items()}
            compute, rsu_load = {}, {}
            for j, replies in calls.items():
                try:
                    for reply in svc.collect(keys.rsu_offload(j), replies, OffloadReply):
                        if {r.task_id for r in reply.results} != {t.task_id for t in offloads[j]}:
                            svc.bad_reply(keys.rsu_offload(j), ProtoError("results are not this request's tasks"))
                        compute.update({r.task_id: r.compute_s for r in reply.results})
                        rsu_load[j] = reply.load_cycles
                except RemoteError as exc:
                    log.error("tick %d: RSU %d: %s", w.tick, j, exc)
            if missing := sorted(set(offloads) - set(rsu_load)):
                self._missing(f"tick {w.tick}: RSU(s) {missing} did not answer their offloads")
            t3 = time.perf_counter()
            for i in range(len(due)):
                a = int(actions[i])
                if a > 0:
                    upload = physics.transmission_delay(due.data[i], uplink[i, a - 1])
                    latency[i] = float(upload) + compute[int(due.task_ids[i])]
                    w.server_load[a - 1] += due.demand[i]
            for j, load in rsu_load.items():
                if load != w.server_load[j]:  # the RSU is the authority: count, log, follow it
                    self.rsu_resyncs += 1
                    log.warning("tick %d: RSU %d backlog %r != mirror %r; resynced", w.tick, j, load,
                                float(w.server_load[j]))
                    w.server_load[j] = load
            by_host: dict[str, list[int]] = defaultdict(list)  # where each vehicle is now
            for i, vid in enumerate(due.vids):
                by_host[self.host_of[vid]].append(i)
            calls = {h: svc.start_request(keys.host_outcome(h), OutcomeRequest(tick=w.tick, outcomes=[
                Outcome(vid=due.vids[i], task_id=int(due.task_ids[i]), action=int(actions[i]),
                        latency_s=float(latency[i])) for i in idx]), timeout=self.host_timeout)
                for h, idx in by_host.items()}  # fmt: skip
            for h, replies in calls.items():
                try:
                    if not svc.collect(keys.host_outcome(h), replies, Ack):
                        raise RemoteError("no answer")
                except RemoteError as exc:
                    if self.svc.stop.is_set():
                        raise _Stopping(f"tick {w.tick}: host {h} gone while stopping") from None
                    log.warning("host %s did not acknowledge tick %d's outcomes (%s): treating it as failed",
                                h, w.tick, exc)
                    self._host_failed(h)
            t4 = time.perf_counter()
            self.timings.append((w.tick, len(due), 1e3 * (t1 - t0), 1e3 * (t2 - t1), 1e3 * (t3 - t2), 1e3 * (t4 - t3)))
            metrics = [TaskMetric(sim_time=w.t, vehicle=due.vids[i], task_id=int(due.task_ids[i]),
                                  template=int(due.template[i]), demand_cycles=float(due.demand[i]),
                                  data_bits=float(due.data[i]), action=int(actions[i]),
                                  latency_s=float(latency[i]), phase=w.phase) for i in range(len(due))]
        self.metrics_pub.put(encode(TickMetrics(tick=w.tick, t=w.t, tasks=metrics,
                                                server_rate_hz=w.server_rate.tolist(), vehicles=len(w.fleet))))
        self.clock_pub.put(encode(Clock(tick=w.tick, t=w.t, phase=w.phase, vehicles=len(w.fleet),
                                        hosts=len(self.hosts), late_decisions=self.late_decisions)))
        self._handle_controls()

    def _missing(self, what: str) -> None:
        """A reply that never came: the end of the run when we are stopping (the stack goes down together),
        an error otherwise (a task without its result must not be recorded)."""
        if self.svc.stop.is_set():
            raise _Stopping(what)
        raise RuntimeError(what)

    def run(self, start_held: bool) -> None:
        self._wait_for_hosts(self.min_hosts)
        if start_held:
            self._hold("start")
        t_wall0 = time.monotonic()
        self.run_started = time.perf_counter()
        while not self.svc.stop.is_set() and self.world.t < self.sc.duration_s - 1e-9:
            try:
                self.tick()
            except _Stopping as exc:
                log.info("stopping mid-tick (%s)", exc)
                break
            self._maybe_backup()
            if self.info.clock == "realtime":  # pace: tick k ends at k * step / speed of wall time
                ahead = t_wall0 + self.world.tick * self.sc.step_s / self.info.speed - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
        self.done = True
        self.run_wall_s = time.perf_counter() - self.run_started
        log.info("run complete at t=%g s: %d tasks, %d late decisions, %d agent states lost, %d restored from "
                 "backups, %d RSU resyncs", self.world.t, self.world.task_counter, self.late_decisions,
                 self.lost_states, self.restored_states, self.rsu_resyncs)


class _Stopping(Exception):
    """A tick cut short by shutdown."""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="pt_simulator", description=__doc__)
    p.add_argument("--scenario", default="reference")
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--policy", choices=["d3qn", "random"], default="d3qn")
    p.add_argument("--no-learning", action="store_true")
    p.add_argument("--temperature", type=float, default=None, help="every agent acts at this temperature")
    p.add_argument("--preset-agents", default=None, help="checkpoint file: vehicles start from these agents")
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--speed", type=float, default=1.0, help="realtime: simulated seconds per wall second")
    p.add_argument("--min-hosts", type=int, default=1)
    p.add_argument("--start-held", action="store_true", help="wait for pt/control resume before tick 1")
    p.add_argument("--linger", action="store_true", help="keep answering queries after the run ends")
    p.add_argument("--save-agents", default=None, help="at the end, write every agent's state to this file")
    p.add_argument("--rsu-status", choices=["mirror", "query"], default="mirror",
                   help="server state for observations: the exact mirror (checked on every offload) or a query")
    p.add_argument("--backup-every", type=float, default=0.0, metavar="S",
                   help="fetch every agent's state each S simulated seconds, so a killed host's vehicles restart "
                        "from it (0: off)")
    p.add_argument("--timings", default=None, help="at the end, write per-tick round-trip times (JSON) here")
    add_common_args(p)
    args = p.parse_args(argv)
    setup_logging(args.log_level, "pt")

    sc = load_scenario(args.scenario).scaled(args.time_scale)
    preset = None
    if args.preset_agents:
        from twinloop.checkpoint import load_agents

        preset, _ = load_agents(args.preset_agents)
    info = RunInfo(deployment=args.deployment, scenario=sc.model_dump(mode="json"), seed=args.seed,
                   policy=args.policy, learning=not args.no_learning, temperature_override=args.temperature,
                   clock=args.clock, speed=args.speed, preset_agents=preset is not None)
    svc = Service("pt", args.connect, args.deployment)
    svc.install_signal_handlers()
    info_blob = encode(info)
    svc.serve(svc.keys.pt_scenario, lambda q: info_blob, inline=True)
    world = World(sc, args.seed)
    pt = PhysicalTwin(svc, info, world, args.min_hosts, preset)
    pt.rsu_status = args.rsu_status
    pt.backup_every_s = args.backup_every
    svc.session.declare_queryable(svc.keys.pt_control, pt.on_control)
    svc.session.declare_queryable(svc.keys.pt_snapshot, pt.on_control)
    svc.session.liveliness().declare_subscriber(svc.keys.alive_all("host"), pt.on_host_token, history=True)
    svc.token(svc.keys.alive("pt", "pt"))
    svc.ready()
    svc.wait_alive(svc.keys.alive_all("rsu"), sc.n_servers)
    log.info("%d RSUs alive; scenario %s, seed %d, clock %s", sc.n_servers, sc.name, args.seed, args.clock)
    try:
        pt.run(args.start_held)
        if args.save_agents and not svc.stop.is_set():
            pt.save_agents(args.save_agents)
        if args.timings:
            import json

            Path(args.timings).write_text(json.dumps({
                "late_decisions": pt.late_decisions, "rsu_resyncs": pt.rsu_resyncs, "run_wall_s": pt.run_wall_s, "sim_s": world.t,
                "ticks": world.tick, "columns": [
                "tick", "tasks", "status_ms", "decide_ms", "offload_ms", "outcome_ms"], "rows": pt.timings}))
        svc.session.put(svc.keys.pt_done, encode(Done(tick=world.tick, t=world.t, tasks=world.task_counter)))
        while args.linger and not svc.stop.is_set():
            pt._handle_controls()
            time.sleep(0.01)
    finally:
        world.close()
        svc.close()
    return 0

