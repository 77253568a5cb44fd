"""pt_simulator: the physical world and its clock (the core's World and its one tick, `PhysicalLoop`).

Each tick is the core's: the world advances (vehicles join and leave through host/<h>/assign and release;
rate changes go to rsu/<j>/event), then the agent side decides (host/<h>/decide), the server side
accepts the offloads in vehicle order (rsu/<j>/offload), and the agents learn from the latencies
(host/<h>/outcome); the PT publishes metrics/tasks and pt/clock. The RSUs' queues are mirrored exactly in
the World (the same drain, every offload) and checked against every offload reply.

Clocks: `lockstep` (a tick advances once every reply of the previous one is in: deterministic, as fast
as the machine allows) and `realtime` (ticks paced to the wall clock at --speed; a decision that misses
its tick's deadline is counted as late and still applied: no task is dropped).
Holds (pt/control hold_at) stop the clock before a tick's tasks, where the twin's snapshot is consistent.

Checkpoints (--checkpoint-dir, every --checkpoint-every-s simulated seconds and after every tick that held): the
world and every agent between two ticks (services.pt_simulator.checkpoint). A PT started with a checkpoint in its
directory resumes that run under its run id, as its next incarnation: the world is replayed to the checkpoint's
tick, the RSUs and vehicles are placed again from it, and the ticks since are run again (the orchestrator's ledger
records each replayed task once). A resume that is impossible ends the run, incomplete, with its reason.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
import uuid
from collections import Counter
from dataclasses import asdict, replace
from functools import partial
from pathlib import Path
from typing import ClassVar, Literal, Self

import numpy as np
import zenoh
from pydantic import Field, NonNegativeFloat, PositiveFloat, field_validator, model_validator

from proto import ProtoError, decode, decode_agent_blob, encode, encode_agent_blob
from proto.keys import is_chunk
from proto.messages import (
    Clock,
    Control,
    ControlReply,
    Done,
    DrawnTask,
    FleetPositions,
    Held,
    Hold,
    Observed,
    PhaseAnnouncement,
    RunInfo,
    TaskMetric,
    TickMetrics,
    VehicleState,
    WorldSnapshot,
)
from services.common import (
    REJECTED,
    UNEXPECTED_REPLIER,
    RemoteError,
    RouterLost,
    Service,
    query_payload,
    refuse_unsupported,
    replier_of,
    set_log_context,
    setup_logging,
)
from services.pt_simulator.checkpoint import (
    AgentCopy,
    PtCheckpoint,
    checkpoint_path,
    read_checkpoint,
    remove_checkpoint,
    write_checkpoint,
)
from services.pt_simulator.lease import LEASED_KINDS, PT_HOLDER, HoldLease
from services.pt_simulator.placement import Placement, PlacementSettings
from services.pt_simulator.sides import SideTimeouts, Stopping, ZenohAgents, ZenohHosts, ZenohServers
from services.settings import ServiceSettings
from twinloop.checkpoint import load_agents
from twinloop.offline import OfflineAgents
from twinloop.policies import DEFAULT_POLICY, AgentStateError, check_policy_name, load_policy
from twinloop.scenario import load_scenario
from twinloop.tick import MissingReply, PhysicalLoop
from twinloop.world import ResumeError, World

log = logging.getLogger("twinloop.pt")


class PtSettings(ServiceSettings):
    """Everything the PT is told (services.settings: each a flag and a TWINLOOP_ variable)."""

    prog: ClassVar[str] = "pt_simulator"

    scenario: str = "reference"
    """a shipped scenario's name or a YAML file"""
    time_scale: PositiveFloat = 1.0
    """the scenario's times scaled by this (a shorter run of the same shape)"""
    seed: int = Field(1, ge=0)
    policy: str = DEFAULT_POLICY
    """the registered policy every vehicle's agent runs (twinloop.policies)"""
    learning: bool = True
    """the agents learn online (--no-learning: they only act)"""
    temperature: PositiveFloat | None = None
    """every agent acts at this temperature"""
    preset_agents: str | None = None
    """a checkpoint file: vehicles start from these agents"""
    preset_as_reference: bool = False
    """with --preset-agents: the reference's Offline (missing ids clone an agent, all at tau_start)"""
    clock: Literal["lockstep", "realtime"] = "lockstep"
    speed: PositiveFloat = 1.0
    """realtime: simulated seconds per wall second"""
    min_hosts: int = Field(1, ge=1)
    """the run starts once this many vehicle hosts are up"""
    start_held: bool = False
    """wait for pt/control resume before tick 1"""
    linger: bool = False
    """keep answering queries after the run ends"""
    save_agents: str | None = None
    """at the end, write every agent's state to this file"""
    backup_every_s: NonNegativeFloat = 0.0
    """fetch every agent's state each this many simulated seconds, so a killed host's vehicles restart from it
    (0: off)"""
    backup_timeout_s: PositiveFloat = 10.0
    """a backup's replies: a vehicle moved meanwhile never answers"""
    agent_state_timeout_s: PositiveFloat = 60.0
    """fetching one agent's state for the checkpoint"""
    metrics_history_ticks: int = Field(7200, ge=1)
    """tick metrics kept for a restarted orchestrator (an hour at 0.5 s ticks)"""
    fleet_period_s: PositiveFloat = 0.2
    """wall seconds between two pt/fleet publications (the dashboard's map)"""
    timings: str | None = None
    """at the end, write per-tick round-trip times (JSON) here"""
    checkpoint_dir: str | None = None
    """keep a checkpoint of the world and every agent here; a PT started with one there resumes its run"""
    checkpoint_every_s: NonNegativeFloat = 0.0
    """with --checkpoint-dir: a checkpoint every this many simulated seconds (0: none but after holds)"""
    checkpoint_window: int = Field(64, ge=1)
    """agent copies asked of one host at once (each ~1.8 MB)"""
    sides: SideTimeouts = SideTimeouts()
    placement: PlacementSettings = PlacementSettings()

    @field_validator("policy")
    @classmethod
    def _registered(cls, value: str) -> str:
        return check_policy_name(value)

    @model_validator(mode="after")
    def _relations(self) -> Self:
        if self.preset_as_reference and not self.preset_agents:
            raise ValueError("--preset-as-reference needs --preset-agents")
        if not self.sides.rsu_restore_s < self.sides.rsu_restart_s:
            raise ValueError(f"one RSU restore ({self.sides.rsu_restore_s:g} s) must fit in the time a restarted RSU "
                             f"has to be back ({self.sides.rsu_restart_s:g} s)")
        return self


MAX_PENDING_HOLDS = 1024  # holds armed and not yet reached: far more than any schedule arms


class NotInHold(Exception):
    """A resume named holds the PT is not in."""


class PhysicalTwin:
    """The PT: the core tick over Zenoh, holds and control, Phi for the twin, agent backups."""

    def __init__(self, svc: Service, settings: PtSettings, info: RunInfo, world: World,
                 preset: OfflineAgents | None):
        self.svc, self.settings, self.info, self.world, self.keys = svc, settings, info, world, svc.keys
        self.sc = world.sc
        self.preset = preset  # the agents vehicles start from as they join (Offline)
        self.policy = load_policy(info.policy)
        self.signature = self.policy.signature(self.sc)  # what every agent blob of this run carries
        self.placement = Placement(world, info.run_id, ZenohHosts(svc, settings.sides), settings.placement,
                                   svc.stop.is_set, lambda host, why: svc.rejects.reject(self.keys.alive("host", host), why),
                                   keep_departed=settings.save_agents is not None)
        realtime = settings.clock == "realtime"
        self.agents = ZenohAgents(svc, self.placement, self.sc.n_servers, settings.sides,
                                  self.sc.step_s / settings.speed if realtime else None)
        self.servers = ZenohServers(svc, settings.sides, lambda: self.sc.phases[self.world.phase].name,
                                    lambda j: (world.tick, float(world.server_rate[j]), float(world.server_load[j])),
                                    info.run_id)
        self.loop = PhysicalLoop(world, self.agents, self.servers, record_timings=settings.timings is not None)
        self.loop.temperature = info.temperature_override
        self.incarnation = 0  # resumes of this run from a checkpoint (services.pt_simulator.checkpoint)
        self.resume_agents: dict[str, AgentCopy] | None = None  # a resumed PT's vehicles, placed once hosts are up
        self.rsu_restores_before = 0  # RSU restores its earlier incarnations counted
        # a tick starts only with the router there (a restart is ridden out before anyone is asked anything)
        self.loop.before_tasks += [lambda: svc.ride_out_router_outage(settle=False), self.servers.restore_restarted,
                                   self._announce_phase, self._holds_due, self.placement.apply_host_changes]
        self.control: queue.Queue = queue.Queue()
        self.holds: list[tuple[float, Hold]] = []  # (time, why), in time order, then arming order
        self.held = False
        self.lease = HoldLease()  # each orchestrator's, on the holds it arms (services.pt_simulator.lease)
        self.held_at: list[Hold] = []  # the holds the PT is in now (empty while it runs)
        self.holds_lapsed = 0  # holds gone on from because that lease lapsed
        self.done = False
        self.incomplete: str | None = None  # why the run ended before its end (an RSU lost, a tick unanswered)
        self.run_wall_s = 0.0
        self.behind_ms: dict[int, float] = {}  # realtime: tick -> how long after its wall deadline it ended
        self._phase_seen = -1
        self._next_backup_t = 0.0
        self._next_checkpoint_t = settings.checkpoint_every_s
        self._checkpoint_asked = False  # a hold in this tick (or a realtime sync landed): checkpoint at its end
        self.checkpoints = 0
        self._backup_thread: threading.Thread | None = None
        self._backups_logged = False
        self.clock_pub = svc.publisher(self.keys.pt_clock)
        self.fleet_pub = svc.publisher(self.keys.pt_fleet, droppable=True)  # monitoring: never holds a tick up
        self.fleet_due = 0.0  # time.monotonic() of the next pt/fleet publication
        # kept for a late orchestrator (a restarted one recovers what it missed): the run's ticks, at most
        self.metrics_pub = svc.publisher(self.keys.metrics_tasks,
                                         history=min(self.sc.last_tick + 1, settings.metrics_history_ticks))
        self.held_pub = svc.publisher(self.keys.pt_held, history=1)  # a hold heard late is not a PT held for ever
        self.done_pub = svc.publisher(self.keys.pt_done, history=1)  # an orchestrator down at the end gets it later
        world.on_join.append(self._join)
        world.on_leave.append(self.placement.leave)

    # ---- vehicles -------------------------------------------------------------------------------
    def on_host_token(self, sample: zenoh.Sample) -> None:  # Zenoh callback: only enqueue
        key = str(sample.key_expr)
        host = key.rsplit("/", 1)[-1]
        if not is_chunk(host):  # a host-role session may declare any name; the PT keys its requests by it
            self.svc.rejects.reject(key, "host token: the name is not one key chunk ([A-Za-z0-9_.-]+)")
            return
        self.placement.host_event(host, sample.kind == zenoh.SampleKind.PUT)

    def on_rsu_token(self, sample: zenoh.Sample) -> None:  # Zenoh callback: only record
        self.servers.on_rsu_token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _join(self, vid: str, number: int, state) -> None:
        state = self.preset.state_for(vid, number) if self.preset is not None else None
        self.placement.home(vid, None if state is None else encode_agent_blob(vid, 0, state))

    def save_agents(self, path: str) -> None:
        """Every vehicle's last agent state (present ones fetched now) as a checkpoint file (Offline)."""
        from twinloop.checkpoint import save_agents

        blobs = dict(self.placement.departed)
        for vid, host in self.placement.host_of.items():
            got = self.svc.request(self.keys.agent_state(vid), None, None, timeout=self.settings.agent_state_timeout_s,
                                   replier=self.keys.host(host))
            if got:
                blobs[vid] = got[0]
        agents = {vid: decode_agent_blob(b, self.signature)[2] for vid, b in blobs.items()}
        save_agents(path, agents, {"scenario": self.sc.name, "seed": self.world.seed, "time_s": self.world.t})
        log.info("saved %d agents to %s", len(agents), path)

    def _maybe_backup(self) -> None:
        """Every backup_every_s simulated seconds, fetch every present agent's state in the background (the
        hosts answer between their tick messages, so each blob is one consistent agent)."""
        every = self.settings.backup_every_s
        if every <= 0 or self.world.t < self._next_backup_t:
            return
        if self._backup_thread is not None and self._backup_thread.is_alive():
            return  # the previous one is still arriving
        self._next_backup_t = self.world.t + every
        replies = self.svc.start_request(self.keys.agent_state_all, None, timeout=self.settings.backup_timeout_s)
        holders = self._sessions({vid: self.keys.host(h) for vid, h in self.placement.host_of.items()})

        def collect() -> None:
            got = 0
            for reply in replies:
                if reply.ok is None:
                    continue
                key = str(reply.ok.key_expr)
                vid = key.split("/")[-2]
                if replier_of(reply) != holders.get(vid):  # only the host that held it when asked
                    self.svc.rejects.reject(key, f"{UNEXPECTED_REPLIER}: a backup from session {replier_of(reply)}, "
                                                 "not its host's")
                    continue
                blob = reply.ok.payload.to_bytes()
                try:  # a blob that would not restore must not replace the last good one
                    self.policy.check_state(self.sc, decode_agent_blob(blob, self.signature, expect_agent=vid)[2])
                except (ProtoError, AgentStateError) as exc:
                    self.svc.rejects.reject(key, f"backup: {exc}")
                    continue
                self.placement.keep_backup(vid, blob)
                got += 1
            log.log(logging.INFO if not self._backups_logged else logging.DEBUG, "backup: %d agent states", got)
            self._backups_logged = True

        self._backup_thread = threading.Thread(target=collect, name="backup", daemon=True)
        self._backup_thread.start()

    # ---- control ------------------------------------------------------------------------------
    def on_control(self, query: zenoh.Query) -> None:  # Zenoh callback: only enqueue
        self.control.put(query)

    def _status(self, ok: bool = True, error: str = "") -> ControlReply:
        w, p = self.world, self.placement
        return ControlReply(ok=ok, tick=w.tick, t=w.t, held=self.held, done=self.done, phase=max(w.phase, 0),
                            holds=[t for t, _ in self.holds], held_ids=[h.hold_id for h in self.held_at], vehicles=dict(p.host_of), hosts=list(p.hosts),
                            late_decisions=self.agents.late_decisions, lost_states=p.lost_states,
                            restored_states=p.restored_states, moved_vehicles=p.moved, rsu_resyncs=self.loop.resyncs,
                            rsu_restores=self.servers.restores, incarnation=self.incarnation,
                            holds_lapsed=self.holds_lapsed,
                            rejected_payloads=dict(self.svc.rejects.counts), error=error)

    def _apply_control(self, msg: Control) -> bool:
        """One control request; True when it resumes the clock."""
        if msg.op == "hold_at":
            if msg.t is None or msg.hold is None:
                raise ValueError("hold_at needs t and hold")
            if msg.hold.kind not in LEASED_KINDS or msg.hold.holder == PT_HOLDER:
                raise ValueError(f"a {msg.hold.kind} hold of holder {msg.hold.holder} is the PT's own to arm")
            if len(self.holds) >= MAX_PENDING_HOLDS:
                raise ValueError(f"{MAX_PENDING_HOLDS} holds are armed already")
            self.holds.append((msg.t, msg.hold))
            self.holds.sort(key=lambda h: h[0])  # stable: holds at one time stay in arming order
        elif msg.op == "renew":
            if msg.value is None or msg.holder is None:
                raise ValueError("renew needs value (the lease's seconds) and holder")
            self.lease.renew(msg.holder, time.monotonic(), msg.value)
        elif msg.op == "resume":
            at = [h.hold_id for h in self.held_at]
            if not at or sorted(msg.hold_ids) != sorted(at):
                raise NotInHold(f"the PT is in {', '.join(at) or 'no hold'}, not in {', '.join(msg.hold_ids) or 'none'}")
        elif msg.op == "set_temperature":
            if msg.value is None:
                raise ValueError("set_temperature needs value")
            self.loop.temperature = msg.value
        elif msg.op == "checkpoint":  # a realtime sync landed: no replay may undo it
            self._checkpoint_asked = self.settings.checkpoint_dir is not None
        elif msg.op == "stop":
            self.svc.stop.set()
        return msg.op in ("resume", "stop")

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
                resumed |= self._apply_control(decode(query_payload(query), Control))
                query.reply(query.key_expr, encode(self._status()))
            except NotInHold as exc:  # a resume of a hold the PT went on from (its lease lapsed): it asks nothing
                query.reply(query.key_expr, encode(self._status(ok=False, error=str(exc))))
            except Exception as exc:
                self.svc.rejects.reject(str(query.key_expr), str(exc))
                query.reply_err(f"{REJECTED}{exc}".encode())
            finally:
                query.drop()

    def _holds_due(self) -> None:
        """Every hold due at this tick boundary, at once."""
        w = self.world
        due = [h for t, h in self.holds if w.t >= t - 1e-9]
        if due:
            self.holds = self.holds[len(due):]
            self._hold(due)

    def _hold(self, holds: list[Hold]) -> None:
        self.held, self.held_at = True, holds
        # a sync or a trigger may change agents (a resumed PT's own hold changes nothing): checkpoint after it
        self._checkpoint_asked = self.world.tick > 0 and any(h.kind != "resume" for h in holds)
        self.held_pub.put(encode(Held(run_id=self.info.run_id, tick=self.world.tick, t=self.world.t, holds=holds,
                                      incarnation=self.incarnation)))
        while not self.svc.stop.is_set():
            self.svc.beat()  # held is progress too: the orchestrator or the twin decides when it ends
            if self._handle_controls():
                break
            if why := self.lease.ends(holds, time.monotonic()):
                log.warning("%s: the hold at t = %g s (%s) ends without it", why, self.world.t,
                            ", ".join(h.kind for h in holds))
                self.holds_lapsed += 1
                break
            self.servers.restore_restarted()  # the twin's snapshot reads the RSUs while held
            self.placement.apply_host_changes(rebalance=False)
            time.sleep(0.002)
        self.held, self.held_at = False, []

    def _snapshot(self) -> WorldSnapshot:
        s = self.world.snapshot()
        return WorldSnapshot(
            time_s=s.time_s, tick=self.world.tick, phase=s.phase, server_xy=s.server_xy.tolist(),
            server_rate_hz=s.server_rate_hz.tolist(), server_load_cycles=s.server_load_cycles.tolist(),
            vehicles=[VehicleState(**v.__dict__) for v in s.vehicles], arrival_mean_s=s.arrival_mean_s,
            weights=s.weights, demand_multiplier=s.demand_multiplier, data_multiplier=s.data_multiplier,
            speed_factor=s.speed_factor, observed=Observed(**s.observed.__dict__) if s.observed is not None else None,
            agent_sessions=self._sessions(
                {vid: self.keys.host(h) for vid, h in self.placement.host_of.items()}),
            server_sessions=[self.svc.repliers.session_of(self.keys.rsu(j)) for j in range(self.sc.n_servers)],
        )  # fmt: skip

    def _sessions(self, names: dict) -> dict:
        """{k: the session bound to names[k]} for every bound name (services.common.Repliers)."""
        return {k: z for k, name in names.items() if (z := self.svc.repliers.session_of(name)) is not None}

    def _announce_phase(self) -> None:
        w = self.world
        if w.phase != self._phase_seen:
            self._phase_seen = w.phase
            self.svc.session.put(self.keys.pt_phase, encode(PhaseAnnouncement(
                phase=w.phase, name=self.sc.phases[w.phase].name, t=w.t)))

    # ---- the run ----------------------------------------------------------------------------------
    def tick(self) -> None:
        w = self.world
        self.agents.learned = None
        records = self.loop.step()
        self.svc.beat()
        legs = self.loop.last_timing
        self.metrics_pub.put(encode(TickMetrics(
            run_id=self.info.run_id, tick=w.tick, t=w.t, tasks=[TaskMetric(**asdict(r)) for r in records],
            generated_total=w.task_counter, incarnation=self.incarnation, server_rate_hz=w.server_rate.tolist(), vehicles=len(w.fleet),
            server_load_cycles=w.server_load.tolist(), vehicles_per_host=Counter(self.placement.host_of.values()),
            late_decisions=self.agents.late_decisions, decide_ms=legs and legs.decide_ms,
            offload_ms=legs and legs.offload_ms, outcome_ms=legs and legs.outcome_ms,
            lost_states=self.placement.lost_states, restored_states=self.placement.restored_states,
            learned=self.agents.learned)))
        self._publish_fleet()
        self.clock_pub.put(encode(Clock(tick=w.tick, t=w.t, phase=w.phase, vehicles=len(w.fleet),
                                        hosts=len(self.placement.hosts), late_decisions=self.agents.late_decisions)))
        self._handle_controls()

    def _publish_fleet(self) -> None:
        """The vehicles' positions, at most once per fleet_period_s of wall time (reading them changes nothing)."""
        if (now := time.monotonic()) < self.fleet_due:
            return
        self.fleet_due = now + self.settings.fleet_period_s
        w = self.world
        xy = w.mobility.positions(w.fleet.ids) if len(w.fleet) else np.zeros((0, 2))
        placed = np.isfinite(xy).all(axis=1)  # a vehicle SUMO has not inserted yet has no position
        self.fleet_pub.put(encode(FleetPositions(
            run_id=self.info.run_id, tick=w.tick, t=w.t, vehicles=[v for v, ok in zip(w.fleet.ids, placed, strict=True) if ok],
            x=xy[placed, 0].tolist(), y=xy[placed, 1].tolist())))

    def run(self) -> None:
        self.placement.wait_for_hosts(self.settings.min_hosts)
        if self.resume_agents is not None:
            self._place_resumed()
        if self.settings.start_held:
            kind = "resume" if self.incarnation else "start"
            self._hold([Hold(kind=kind, hold_id=f"{PT_HOLDER}.{kind}{self.incarnation}")])
        t_wall0, tick0 = time.monotonic(), self.world.tick
        started = time.perf_counter()
        while not self.svc.stop.is_set() and self.world.t < self.sc.duration_s - 1e-9:
            try:
                self.tick()
            except Stopping as exc:
                log.info("stopping mid-tick (%s)", exc)
                break
            except (MissingReply, RouterLost) as exc:
                if self.svc.stop.is_set():
                    log.info("stopping mid-tick (%s)", exc)
                else:  # a reply that never came: the tick's tasks have no result and are not recorded
                    self.incomplete = f"t = {self.world.t:g} s: {exc}"
                    log.error("the run ends incomplete at %s", self.incomplete)
                break
            self._maybe_backup()
            self._maybe_checkpoint()
            if self.settings.clock == "realtime":  # pace: tick k ends at k * step / speed of wall time
                ahead = t_wall0 + (self.world.tick - tick0) * self.sc.step_s / self.settings.speed - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
                else:
                    self.behind_ms[self.world.tick] = -1e3 * ahead
        self.done = True
        self.run_wall_s = time.perf_counter() - started
        p = self.placement
        log.info("run %s at t=%g s: %d tasks, %d late decisions, %d agent states lost, %d restored from "
                 "backups, %d RSU resyncs, %d RSU restores", "incomplete" if self.incomplete else "complete",
                 self.world.t, self.world.task_counter, self.agents.late_decisions, p.lost_states,
                 p.restored_states, self.loop.resyncs, self.servers.restores)

    # ---- checkpoint and resume --------------------------------------------------------------------
    def _counters(self) -> dict[str, int]:
        p = self.placement
        return {"late_decisions": self.agents.late_decisions, "lost_states": p.lost_states,
                "restored_states": p.restored_states, "moved": p.moved, "rsu_resyncs": self.loop.resyncs,
                "rsu_restores": self.servers.restores}

    def _maybe_checkpoint(self) -> None:
        """Between two ticks: a checkpoint every checkpoint_every_s simulated seconds, and after a tick that held
        (so no replay ever crosses a twin's trigger or sync). A copy that does not come skips this checkpoint (the
        previous one stays); the run goes on either way."""
        s, w = self.settings, self.world
        if s.checkpoint_dir is None or w.t >= self.sc.duration_s - 1e-9:
            return
        if not self._checkpoint_asked and (s.checkpoint_every_s <= 0 or w.t < self._next_checkpoint_t - 1e-9):
            return
        self._checkpoint_asked = False
        self._next_checkpoint_t = w.t + s.checkpoint_every_s
        started = time.perf_counter()
        try:
            copies = self.placement.copies(s.checkpoint_window)
        except RemoteError as exc:
            log.warning("no checkpoint at tick %d (the previous one stays): %s", w.tick, exc)
            return
        if missing := sorted(set(w.fleet.ids) - set(copies)):
            log.warning("no checkpoint at tick %d (the previous one stays): %s is on no host", w.tick, missing[0])
            return
        agents = {vid: AgentCopy(copies[vid].agent_blob, copies[vid].stream) for vid in w.fleet.ids}
        size = write_checkpoint(s.checkpoint_dir, PtCheckpoint(
            info=self.info, incarnation=self.incarnation, world=w.capture(), holds=list(self.holds),
            temperature=self.loop.temperature, next_backup_t=self._next_backup_t, counters=self._counters(),
            agents=agents, departed=dict(self.placement.departed)))
        for vid, copy in agents.items():  # the freshest backups there are
            if copy.blob is not None:
                self.placement.keep_backup(vid, copy.blob)
        self.checkpoints += 1
        log.log(logging.INFO if self.checkpoints == 1 else logging.DEBUG,
                "checkpoint at tick %d (t = %g s): %d agents, %.1f MB in %.2f s", w.tick, w.t, len(agents),
                size / 1e6, time.perf_counter() - started)

    def take_up(self, cp: PtCheckpoint) -> None:
        """A resumed PT (its world replayed to the checkpoint's tick): the PT's state as it was there, as the run's
        next incarnation; the vehicles are placed once hosts are up (`run`)."""
        self.incarnation = cp.incarnation + 1
        self.placement.incarnation = self.servers.incarnation = self.incarnation
        self.holds = list(cp.holds)
        self.loop.temperature = cp.temperature
        self.loop.resumed()
        self._next_backup_t = cp.next_backup_t
        self._next_checkpoint_t = self.world.t + self.settings.checkpoint_every_s
        c, p = cp.counters, self.placement
        self.agents.late_decisions = c["late_decisions"]
        p.lost_states, p.restored_states, p.moved = c["lost_states"], c["restored_states"], c["moved"]
        self.loop.resyncs = c["rsu_resyncs"]
        self.rsu_restores_before = c["rsu_restores"]
        p.departed = dict(cp.departed)
        p.backups = {vid: a.blob for vid, a in cp.agents.items() if a.blob is not None}
        self.resume_agents = cp.agents
        self._phase_seen = self.world.phase  # announced by the incarnation before

    def _place_resumed(self) -> None:
        """Every vehicle of the checkpoint on a live host, with its agent and stream as they were there (a host
        that held vehicles of the earlier incarnation drops them at its first Assign of this one)."""
        started = time.perf_counter()
        agents, self.resume_agents = self.resume_agents or {}, None
        for vid in self.world.fleet.ids:
            self.placement.home(vid, agents[vid].blob, stream=agents[vid].stream)
        log.warning("resumed run %s at tick %d (t = %g s) as incarnation %d: %d vehicles placed in %.2f s",
                    self.info.run_id, self.world.tick, self.world.t, self.incarnation, len(agents),
                    time.perf_counter() - started)

    def failed_tasks(self) -> list[DrawnTask]:
        """An incomplete run's cut tick: its tasks, each to be recorded once as failed."""
        if self.incomplete is None:
            return []
        return [DrawnTask(**{f: getattr(r, f) for f in DrawnTask.model_fields}) for r in self.loop.unresolved()]

    def write_timings(self, path: str) -> None:
        """Per-tick round-trip times of the run (JSON), for `twinloop bench`."""
        rows = [[t.tick, t.tasks, t.decide_ms, t.offload_ms, t.outcome_ms, t.learners, self.behind_ms.get(t.tick, 0.0)]
                for t in self.loop.timings or []]
        Path(path).write_text(json.dumps({
            "late_decisions": self.agents.late_decisions, "rsu_resyncs": self.loop.resyncs,
            "late_ticks": len(self.behind_ms), "run_wall_s": self.run_wall_s, "sim_s": self.world.t,
            "ticks": self.world.tick, "step_s": self.sc.step_s,
            "columns": ["tick", "tasks", "decide_ms", "offload_ms", "outcome_ms", "learners", "behind_ms"],
            "rows": rows}))


def main(argv: list[str] | None = None) -> int:
    settings = PtSettings.parse(argv)
    setup_logging(settings.log, "pt", settings.log_format)

    sc = load_scenario(settings.scenario).scaled(settings.time_scale)
    refuse_unsupported(sc)
    preset = None
    if settings.preset_agents:
        agents, _ = load_agents(settings.preset_agents)
        preset = OfflineAgents(agents, settings.seed, settings.preset_as_reference,
                               partial(load_policy(settings.policy).explore_again, sc))
    configured = RunInfo(deployment=settings.deployment, run_id=uuid.uuid4().hex, scenario=sc.model_dump(mode="json"),
                         seed=settings.seed, policy=settings.policy, learning=settings.learning,
                         temperature_override=settings.temperature, clock=settings.clock, speed=settings.speed,
                         time_scale=settings.time_scale, preset_agents=preset is not None)
    checkpoint = None
    if settings.checkpoint_dir is not None:
        try:
            checkpoint = read_checkpoint(settings.checkpoint_dir)
        except ResumeError as exc:  # kept aside for a post-mortem; the run it was of is declared lost by the orchestrator
            aside = checkpoint_path(settings.checkpoint_dir).with_suffix(".unreadable")
            checkpoint_path(settings.checkpoint_dir).replace(aside)
            log.error("%s: moved to %s; this PT does not start a run in its place", exc, aside)
            return 0
    info = configured if checkpoint is None else checkpoint.info  # a resumed run keeps its id
    set_log_context(run_id=info.run_id)
    svc = Service.of("pt", settings)
    svc.install_signal_handlers()
    info_blob = encode(info)
    svc.serve(svc.keys.pt_scenario, lambda q: info_blob, inline=True)
    world = World(sc, settings.seed)
    pt = PhysicalTwin(svc, settings, info, world, preset)
    svc.session.declare_queryable(svc.keys.pt_control, pt.on_control)
    svc.session.declare_queryable(svc.keys.pt_snapshot, pt.on_control)
    svc.watch_claims("host")  # before their presence: a host's or an RSU's session is known when it joins
    svc.watch_claims("rsu")
    svc.session.liveliness().declare_subscriber(svc.keys.alive_all("host"), pt.on_host_token, history=True)
    svc.token(svc.keys.alive("pt", "pt"))
    svc.ready(heartbeat=False)  # its tick loop beats (services.common.Service.beat)
    try:
        if checkpoint is not None and not resume(pt, checkpoint, configured):
            return 0
        try:
            svc.wait_alive(svc.keys.alive_all("rsu"), sc.n_servers)
            pt.servers.restore_all(sc.n_servers, pt.rsu_restores_before)
            # after the start's restores: a token that comes now is an RSU process that was restarted
            svc.session.liveliness().declare_subscriber(svc.keys.alive_all("rsu"), pt.on_rsu_token)
            log.info("%d RSUs restored; scenario %s, seed %d, clock %s", sc.n_servers, sc.name, settings.seed,
                     settings.clock)
            pt.run()
        except (InterruptedError, Stopping):  # stopped before the run could start
            return 0
        if settings.save_agents and not svc.stop.is_set() and pt.incomplete is None:
            pt.save_agents(settings.save_agents)
        if settings.timings:
            pt.write_timings(settings.timings)
        end_run(pt)
        while settings.linger and not svc.stop.is_set():
            pt._handle_controls()
            time.sleep(0.01)
    finally:
        world.close()
        svc.close()
    return 0


def resume(pt: PhysicalTwin, checkpoint: PtCheckpoint, configured: RunInfo) -> bool:
    """Take up the checkpoint's run as its next incarnation (recorded in the checkpoint at once, so a PT that dies
    again is never the same incarnation twice). False when it cannot be resumed (this PT is configured for another
    run, or the world does not replay to the checkpoint): the checkpoint's run then ends incomplete."""
    try:
        if checkpoint.info.model_dump(exclude={"run_id"}) != configured.model_dump(exclude={"run_id"}):
            raise ResumeError("the checkpoint is of a run with other settings (scenario, seed, policy or clock)")
        started = time.perf_counter()
        pt.world.replay_to(checkpoint.world)
        log.info("world replayed to tick %d (t = %g s) in %.2f s", pt.world.tick, pt.world.t,
                 time.perf_counter() - started)
    except ResumeError as exc:
        pt.incomplete = f"the PT could not resume from its checkpoint at tick {checkpoint.world.tick}: {exc}"
        log.error("%s", pt.incomplete)
        end_run(pt)
        return False
    pt.take_up(checkpoint)
    write_checkpoint(pt.settings.checkpoint_dir, replace(checkpoint, incarnation=pt.incarnation))
    return True


def end_run(pt: PhysicalTwin) -> None:
    """The run is over (at its end, stopped, or incomplete with its reason): pt/done, and no checkpoint left that a
    PT started next would resume."""
    w = pt.world
    pt.done = True
    pt.done_pub.put(encode(Done(run_id=pt.info.run_id, tick=w.tick, t=w.t, tasks=w.task_counter, status=pt._status(),
                                incomplete=pt.incomplete, failed_tasks=pt.failed_tasks())))
    if pt.settings.checkpoint_dir is not None:
        remove_checkpoint(pt.settings.checkpoint_dir)
