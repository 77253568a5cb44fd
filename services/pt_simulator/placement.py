"""Where each vehicle runs: hosts joining and leaving, the least-loaded placement, rebalancing, re-homing
a failed host's vehicles (from their last backup), and the agents' periodic backups.

`Placement` holds no Zenoh: it talks to hosts through a `HostTransport` (the PT's Zenoh adapter, or a fake
in the unit tests). A moved vehicle brings its agent state, its CPU queue and its random stream, so where
it runs never changes what it does.
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Callable
from typing import Protocol

from pydantic import Field, PositiveFloat

from proto.messages import Ack, Assign, Release, Released
from services.common import Rejected, RemoteError
from services.pt_simulator.host_health import HostHealth
from services.settings import Group
from twinloop.world import STREAM_AGENT, World, stream_seed

log = logging.getLogger("twinloop.pt")


class HostTransport(Protocol):
    """How the PT reaches the vehicle hosts. Every call has a bound and raises RemoteError on failure."""

    def assign(self, host: str, msg: Assign) -> Ack: ...

    def release(self, host: str, msg: Release) -> Released | None:
        """The vehicle's state back from the host, or None when the host does not answer."""

    def release_many(self, host: str, msgs: list[Release]) -> dict[str, Released]:
        """Releases sent at once (a host leaving gracefully hands everything back in one go)."""

    def fence(self, host: str, msgs: list[Release]) -> None:
        """Releases nobody waits for: a stalled host that wakes up finds its vehicles gone."""

    def alive(self, host: str) -> bool:
        """Whether the host's liveliness token is on the bus (asked, not heard; a router outage that took this
        session's view of it is ridden out first)."""


class PlacementSettings(Group):
    """Where the PT puts vehicles, and how long it waits for hosts (`--placement.NAME`,
    `TWINLOOP_PLACEMENT__NAME`)."""

    host_wait_s: PositiveFloat = 300.0
    """the run waits this long for its first vehicle hosts"""
    full_retry_s: PositiveFloat = 0.2
    """every host is full: look again after this long"""
    place_wait_s: PositiveFloat = 120.0
    """every host full or not answering this long: the vehicle cannot be placed"""
    unresponsive_s: PositiveFloat = 60.0
    """a host that left an Assign unanswered is offered no vehicle for this long"""
    hand_back_rounds: int = Field(3, ge=1)
    """a leaving host's releases asked again while each round brings some back"""
    max_hosts: int = Field(256, ge=1)
    """hosts admitted at once: any session holding the host role can declare tokens under names of its choosing,
    and each host admitted gets vehicles at the next rebalance; past the bound a new name waits for a place"""
    join_rate_per_s: PositiveFloat = 4.0
    """new hosts admitted per second in the long run (a token bucket): names invented faster wait their turn"""
    join_burst: int = Field(16, ge=1)
    """new hosts admitted at once (the bucket's size): a scale-out of this many joins without waiting"""


class Placement:
    """The vehicles' homes on the live hosts of one run."""

    def __init__(self, world: World, run_id: str, transport: HostTransport,
                 settings: PlacementSettings | None = None, stopping: Callable[[], bool] = lambda: False,
                 refuse: Callable[[str, str], None] = lambda host, why: None, keep_departed: bool = False,
                 clock: Callable[[], float] = time.monotonic):
        self.world = world
        self.run_id = run_id  # in every Assign: a host still holding another run's vehicles drops them
        self.incarnation = 0  # ... and so does one holding vehicles of this run's PT before it was resumed
        self.transport = transport
        self.settings = settings or PlacementSettings()
        self.keep_departed = keep_departed  # each departed vehicle's last agent state (~1.8 MB): only to save agents
        self.stopping = stopping
        self.refuse = refuse  # (host, why): a joining host not admitted, for the PT's reject counts
        self.host_of: dict[str, str] = {}
        self.epoch_of: dict[str, int] = {}  # vid -> the epoch of its live copy (on host_of[vid])
        self.stale: dict[str, list[Release]] = {}  # failed host -> the copies it held (sent again if it comes back)
        self._epochs_issued: dict[str, int] = {}  # vid -> the last epoch sent in an Assign
        self.health = HostHealth(self.settings, clock)  # each host's state: waiting, live, passed over, failed
        self.events: queue.Queue[tuple[str, bool]] = queue.Queue()  # (host, alive), from liveliness callbacks
        self.backups: dict[str, bytes] = {}  # vid -> its agent blob at the last backup
        self.departed: dict[str, bytes] = {}  # vid -> its last agent blob after it left (`keep_departed`)
        self.lost_states = 0  # vehicles restarted with a fresh agent (no backup, or a state no host accepts)
        self.restored_states = 0  # vehicles restarted from their last backup (their host died)
        self.rebalance_due = False  # a host joined during a hold: its share moves after the hold
        self.moved = 0  # vehicles moved by rebalancing

    @property
    def hosts(self) -> list[str]:
        """The admitted hosts, sorted."""
        return self.health.live()

    # ---- hosts come and go --------------------------------------------------------------------------
    def host_event(self, host: str, alive: bool) -> None:
        """A liveliness change (Zenoh callback thread: only enqueue)."""
        self.events.put((host, alive))

    def apply_host_changes(self, rebalance: bool = True) -> None:
        """Apply every pending join and leave first, then move vehicles: when several hosts leave at once (a
        scale-down), none of them is chosen as the new home of another's vehicles. rebalance=False (in a
        hold, while the twin may read or write agents by vehicle key) still takes a leaving host's vehicles
        back, so none is lost, but leaves a new host's share for after the hold."""
        joined, left = self.rebalance_due, []
        latest: dict[str, bool] = {}  # a token that went and came back (a router restart): no change
        while True:
            try:
                host, alive = self.events.get_nowait()
            except queue.Empty:
                break
            latest[host] = alive
        for host, alive in latest.items():
            if alive:
                if not self.health.token_up(host):
                    self.refuse(host, f"host token: {self.settings.max_hosts} hosts wait to join already (max_hosts)")
            elif self.health.token_gone(host) in ("live", "passed_over"):
                if self.transport.alive(host):  # its token went and is back (a router restart): still here
                    log.info("host %s: its token went and came back: it stays", host)
                    continue
                self.health.left(host)
                left.append(host)
                log.info("host %s left (%d hosts)", host, len(self.hosts), extra={"host": host})
        joined |= self._admit_waiting()
        # every leaving host's agents back first, then placed: none waits (on its grace period) for another's
        handed_back = {host: self._hand_back(host, self._vehicles_on(host)) for host in left}
        for host in left:
            self.rehome(host, handed_back[host])
        self.rebalance_due = joined and not rebalance
        if joined and rebalance:
            self.rebalance()

    def load(self) -> dict[str, int]:
        counts = dict.fromkeys(self.hosts, 0)
        for h in self.host_of.values():
            if h in counts:
                counts[h] += 1
        return counts

    def _admit_waiting(self) -> bool:
        """Admit waiting hosts as `HostHealth.admit` allows (max_hosts, the join rate); True when one joined."""
        admitted = self.health.admit()
        for host in admitted:
            self._drop_stale_copies(host)
            log.info("host %s joined (%d hosts)", host, len(self.hosts), extra={"host": host})
        return bool(admitted)

    def wait_for_hosts(self, n: int) -> None:
        deadline = time.monotonic() + self.settings.host_wait_s
        while len(self.hosts) < n:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no vehicle host came up within {self.settings.host_wait_s:g} s (need {n})")
            if self.stopping():
                raise InterruptedError("stopped while waiting for vehicle hosts")
            time.sleep(0.05)
            self.apply_host_changes(rebalance=False)  # placing a vehicle: no moves nested in it

    # ---- placing one vehicle ------------------------------------------------------------------------
    def _place(self, vid: str, assign: Assign) -> bool:
        """Give a vehicle to the least-loaded live host that accepts it; False when every host rejected the
        Assign itself (its agent blob does not validate), so no host ever will. Raises TimeoutError when no host
        took it within `place_wait_s` (every host full, or none answering)."""
        deadline, waiting = time.monotonic() + self.settings.place_wait_s, False
        while True:
            self.wait_for_hosts(1)
            rejected, candidates = 0, self._candidates()
            for host in candidates:
                attempt = assign.model_copy(update={"epoch": self._next_epoch(vid)})
                try:
                    ack = self.transport.assign(host, attempt)
                except RemoteError as exc:
                    rejected += isinstance(exc, Rejected)
                    if not isinstance(exc, Rejected):  # it may still arrive: fenced, so it is never a second copy
                        self.transport.fence(host, [self._release(vid, attempt.epoch)])
                        self.health.unanswered(host)
                    log.warning("assign %s to %s failed: %s%s", vid, host, exc, "" if isinstance(exc, Rejected)
                                else f" (offered nothing for {self.settings.unresponsive_s:g} s)", extra={"vid": vid, "host": host})
                    continue
                if ack.ok:
                    self.host_of[vid], self.epoch_of[vid] = host, attempt.epoch
                    self.health.answered(host)
                    return True
            if candidates and rejected == len(candidates):
                return False
            if time.monotonic() > deadline:
                raise TimeoutError(f"no host took {vid} within {self.settings.place_wait_s:g} s "
                                   f"(hosts {self.hosts}: full or not answering)")
            if not waiting:
                waiting = True
                log.warning("no host takes %s now (full or not answering): retrying for up to %g s", vid,
                            self.settings.place_wait_s)
            time.sleep(self.settings.full_retry_s)  # every host is full: wait for one more
            self.apply_host_changes(rebalance=False)

    def _candidates(self) -> list[str]:
        """Live hosts to offer a vehicle, least loaded first; one that did not answer lately comes only when no
        other is there."""
        load = self.load()
        ordered = sorted(self.hosts, key=lambda h: (load[h], h))
        answering = set(self.health.answering())
        return [h for h in ordered if h in answering] or ordered

    def home(self, vid: str, blob: bytes | None, stream: list[int] | None = None) -> None:
        """Place a vehicle on a live host with this agent (None: a fresh one from its seeded stream); its CPU
        rate and backlog are the PT's mirror of the vehicle, also when it moves: the PT is the authority for
        what it computes, so a host's report of a queue never travels to the next host."""
        w = self.world
        k = w.fleet.ids.index(vid)
        number = int(w.fleet.number[k])
        assign = Assign(run_id=self.run_id, incarnation=self.incarnation, epoch=1, vid=vid, number=number, tick=w.tick,
                        rate_hz=float(w.fleet.rate[k]), load_cycles=float(w.fleet.load[k]),
                        agent_seed=stream_seed(w.seed, STREAM_AGENT, number), agent_blob=blob, stream=stream)
        if self._place(vid, assign):
            return
        if blob is None:
            raise RuntimeError(f"every host rejected the Assign of {vid} (see the hosts' logs)")
        # an agent state no host accepts (say, weights gone non-finite): counted and logged, never a hang
        self.lost_states += 1
        log.error("every host rejected the agent state of %s: it restarts with a fresh agent", vid, extra={"vid": vid})
        if not self._place(vid, assign.model_copy(update={"agent_blob": None, "stream": None})):
            raise RuntimeError(f"every host rejected the Assign of {vid} (see the hosts' logs)")

    def leave(self, vid: str) -> None:
        """The vehicle left the world: its host lets it go; its last state is kept for the end-of-run checkpoint
        only when the run saves its agents (otherwise a long run would hold every departed agent)."""
        self.backups.pop(vid, None)
        host = self.host_of.pop(vid, None)
        if host is None:
            return
        rel = self._release_from(host, vid, self.epoch_of.pop(vid))
        if rel is None:
            log.warning("%s left the world; %s did not hand back its agent (fenced)", vid, host, extra={"vid": vid, "host": host})
            return
        if rel is not None and rel.agent_blob is not None and self.keep_departed:
            self.departed[vid] = rel.agent_blob

    # ---- moving vehicles ------------------------------------------------------------------------------
    def _move(self, vid: str, src: str) -> bool:
        """Release from src (with its state) and place on another host. False if src did not hand it back even
        when asked twice: src has failed (its vehicles restart elsewhere), never a copy left behind on it."""
        rel = self._release_from(src, vid, self.epoch_of[vid])
        if rel is None:
            log.warning("%s did not release %s (asked twice): treating it as failed", src, vid, extra={"vid": vid, "host": src})
            self.host_failed(src)
            return False
        del self.host_of[vid], self.epoch_of[vid]
        self.home(vid, rel.agent_blob, rel.stream)
        return True

    def _release_from(self, host: str, vid: str, epoch: int) -> Released | None:
        """The copy's state back from host, asked again once if the answer is late (a host answers a repeated
        release as the first: a late release is never lost); None if it answers neither."""
        for attempt in (1, 2):
            try:
                rel = self.transport.release(host, self._release(vid, epoch))
            except Rejected as exc:  # it does not hold that copy: nothing to wait for
                log.warning("release of %s from %s refused: %s", vid, host, exc, extra={"vid": vid, "host": host})
                return None
            except RemoteError as exc:
                log.warning("release of %s from %s (try %d): %s", vid, host, attempt, exc, extra={"vid": vid, "host": host})
                rel = None
            if rel is not None:
                return rel
        return None

    def _release(self, vid: str, epoch: int) -> Release:
        return Release(vid=vid, epoch=epoch, tick=self.world.tick)

    def _next_epoch(self, vid: str) -> int:
        self._epochs_issued[vid] = self._epochs_issued.get(vid, 0) + 1
        return self._epochs_issued[vid]

    def rebalance(self) -> None:
        """A new host takes vehicles from the busiest ones until loads differ by at most one. It ends when a
        move does not even the loads out (the idlest host did not take the vehicle: hung, full, or a token with
        nothing behind it), and after at most one move per vehicle."""
        moved = 0
        while moved < len(self.host_of):
            load = self.load()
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
            if sorted(self.load().values()) == sorted(load.values()):
                log.warning("rebalancing stops: %s did not take %s (it went to %s); loads %s", idlest, vid,
                            self.host_of.get(vid), self.load())
                break
        self.moved += moved
        if moved:
            log.info("rebalanced at tick %d: moved %d vehicle(s) over %d hosts", self.world.tick, moved, len(self.hosts))

    def _vehicles_on(self, host: str) -> list[str]:
        return sorted(v for v, h in self.host_of.items() if h == host)

    def rehome(self, gone: str, released: dict[str, Released] | None = None) -> None:
        """A host left: place its vehicles on the other hosts, each with the state the host handed back
        (`released`: a host leaving gracefully, on SIGTERM, still answers, `_hand_back`). A vehicle not handed
        back (`released` None: the host was killed) restarts from its last periodic backup, or fresh when there
        is none."""
        vids = self._vehicles_on(gone)
        released = released or {}
        for vid in vids:
            del self.host_of[vid], self.epoch_of[vid]
            if vid in released:
                r = released[vid]
                self.home(vid, r.agent_blob, r.stream)
                continue
            blob = self.backups.get(vid)
            if blob is None:
                self.lost_states += 1
                log.warning("host %s is gone: %s restarts with a fresh agent (no backup)", gone, vid, extra={"vid": vid, "host": gone})
            else:
                self.restored_states += 1
                log.warning("host %s is gone: %s restarts from its last backup", gone, vid, extra={"vid": vid, "host": gone})
            self.home(vid, blob)
        if released:
            log.info("host %s handed back %d vehicle(s) with their agents", gone, len(released))

    def _hand_back(self, host: str, vids: list[str]) -> dict[str, Released]:
        """A leaving host's releases, all at once; those it did not answer in time are asked again (it answers a
        repeated release as the first) while a round brings some back, at most hand_back_rounds rounds: a host
        handing back many agents on a busy machine is late, not gone (a host that answers none is gone)."""
        released: dict[str, Released] = {}
        for _ in range(self.settings.hand_back_rounds if vids else 0):
            asked = [v for v in vids if v not in released]
            got = self.transport.release_many(host, [self._release(v, self.epoch_of[v]) for v in asked])
            released.update(got)
            if not got or len(released) == len(vids):
                break
            log.warning("host %s handed back %d of %d vehicle(s) in time: asking again for the rest", host,
                        len(released), len(vids), extra={"host": host})
        return released

    def host_failed(self, host: str) -> None:
        """A host that did not answer a tick's request: its vehicles restart elsewhere. A host that is only
        stalled must not keep serving them when it wakes up (two copies of an agent on the bus): it finds their
        releases queued, and should the router have dropped those (it cuts off a stalled session), they are sent
        again when its token comes back, before it takes any vehicle."""
        self.health.failed(host)
        vids = sorted(v for v, h in self.host_of.items() if h == host)
        fences = [self._release(v, self.epoch_of[v]) for v in vids]
        self.stale.setdefault(host, []).extend(fences)
        self.stale = {h: f for h, f in self.stale.items() if h in self.health.states}  # as bounded as the states
        self.transport.fence(host, fences)
        self.rehome(host)

    def _drop_stale_copies(self, host: str) -> None:
        """A host that failed is back: the copies it held are released (their states are not used: those
        vehicles run elsewhere now)."""
        fences = self.stale.pop(host, [])
        if fences:
            dropped = self.transport.release_many(host, fences)
            log.warning("host %s is back after failing: %d of its %d stale copies dropped now (the rest it had "
                        "dropped already)", host, len(dropped), len(fences), extra={"host": host})

    def copies(self, window: int) -> dict[str, Released]:
        """Every placed vehicle's state as its host holds it now, the vehicles staying where they are (the PT's
        checkpoint, between two ticks); at most `window` copies asked of a host at once. Raises RemoteError
        naming the first vehicle whose copy did not come."""
        out: dict[str, Released] = {}
        for host in sorted(set(self.host_of.values())):
            vids = sorted(v for v, h in self.host_of.items() if h == host)
            for i in range(0, len(vids), window):
                asked = [Release(vid=v, epoch=self.epoch_of[v], tick=self.world.tick, keep=True)
                         for v in vids[i:i + window]]
                got = self.transport.release_many(host, asked)
                if missing := [m.vid for m in asked if m.vid not in got]:
                    raise RemoteError(f"{host} did not hand over a copy of {missing[0]} "
                                      f"({len(missing)} of {len(asked)} missing)")
                out.update(got)
        return out

    def keep_backup(self, vid: str, blob: bytes) -> None:
        """A validated periodic backup: kept unless the vehicle left the world while it was on its way."""
        if vid in self.host_of:
            self.backups[vid] = blob
