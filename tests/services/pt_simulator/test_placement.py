"""services/pt_simulator/placement.py against a fake host transport: no Zenoh, no SUMO."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import pytest

from proto.messages import Ack, Assign, Release, Released
from services.common import Rejected, RemoteError
from services.pt_simulator.placement import Placement, PlacementSettings
from twinloop.world import Fleet


@dataclass
class FakeHost:
    capacity: int = 0
    answering: bool = True  # False: a killed or stalled host (every request times out)
    rejects_blobs: bool = False  # refuses every Assign that carries an agent state (as for a bad blob)
    vehicles: dict[str, Assign] = field(default_factory=dict)
    fenced: list[str] = field(default_factory=list)
    released: dict = field(default_factory=dict)
    token: bool = True  # its liveliness token is on the bus (asked now)
    late_releases: int = 0  # this many releases are applied but answered after the PT stopped waiting


class FakeTransport:
    def __init__(self, hosts: dict[str, FakeHost]):
        self.hosts = hosts
        self.assigns: list[tuple[str, Assign]] = []

    def assign(self, host: str, msg: Assign) -> Ack:
        h = self.hosts[host]
        if not h.answering:
            raise RemoteError("timeout")
        if h.rejects_blobs and msg.agent_blob is not None:
            raise Rejected("agent state rejected")
        if h.capacity and len(h.vehicles) >= h.capacity:
            return Ack(ok=False, error="full")
        h.vehicles[msg.vid] = msg
        self.assigns.append((host, msg))
        return Ack(ok=True)

    def release(self, host: str, msg: Release) -> Released | None:
        h = self.hosts[host]
        if not h.answering:
            return None
        if msg.vid not in h.vehicles and (msg.vid, msg.epoch) in h.released:  # asked again: the same answer
            return h.released[(msg.vid, msg.epoch)]
        if msg.keep:  # a checkpoint's copy: the vehicle stays
            a = h.vehicles[msg.vid]
            return Released(vid=msg.vid, rate_hz=a.rate_hz, load_cycles=a.load_cycles,
                            agent_blob=b"state-of-" + msg.vid.encode(), stream=[1, 2, 3, 5, 0, 0])
        a = h.vehicles.pop(msg.vid)
        h.released[(msg.vid, msg.epoch)] = Released(vid=msg.vid, rate_hz=a.rate_hz, load_cycles=a.load_cycles + 1.0,
                                                    agent_blob=b"state-of-" + msg.vid.encode(), stream=[1, 2, 3, 5, 0, 0])
        if h.late_releases > 0:
            h.late_releases -= 1
            return None
        return Released(vid=msg.vid, rate_hz=a.rate_hz, load_cycles=a.load_cycles + 1.0,
                        agent_blob=b"state-of-" + msg.vid.encode(), stream=[1, 2, 3, 5, 0, 0])

    def release_many(self, host: str, msgs: list[Release]) -> dict[str, Released]:
        out = {m.vid: self.release(host, m) for m in msgs}
        return {v: r for v, r in out.items() if r is not None}

    def fence(self, host: str, msgs: list[Release]) -> None:
        self.hosts[host].fenced += [m.vid for m in msgs]

    def alive(self, host: str) -> bool:
        return self.hosts[host].token


def _world(n_vehicles: int) -> SimpleNamespace:
    fleet = Fleet()
    for k in range(n_vehicles):
        fleet.add(f"veh{k:04d}", k, 1e9, 0.0, 1.0, None)
    return SimpleNamespace(fleet=fleet, tick=7, seed=1)


def _placement(hosts: dict[str, FakeHost], n_vehicles: int, keep_departed: bool = False,
               **settings) -> tuple[Placement, FakeTransport]:
    transport = FakeTransport(hosts)
    p = Placement(_world(n_vehicles), "run-1", transport, PlacementSettings(**{"host_wait_s": 0.5, "full_retry_s": 0.01,
                                                                     **settings}), keep_departed=keep_departed)
    for h in hosts:
        p.host_event(h, True)
    p.apply_host_changes()
    return p, transport


def _home_all(p: Placement) -> None:
    for vid in p.world.fleet.ids:
        p.home(vid, None)


def test_least_loaded_host_takes_each_vehicle() -> None:
    p, transport = _placement({"a": FakeHost(), "b": FakeHost()}, 5)
    _home_all(p)
    assert p.load() == {"a": 3, "b": 2}
    first = transport.assigns[0][1]
    assert first.tick == 7 and first.rate_hz == 1e9 and first.agent_blob is None and first.stream is None


def test_a_joining_host_takes_a_share_with_state_and_stream() -> None:
    p, transport = _placement({"a": FakeHost(), "b": FakeHost()}, 6)
    _home_all(p)
    transport.hosts["c"] = FakeHost()
    p.host_event("c", True)
    p.apply_host_changes()
    assert sorted(p.load().values()) == [2, 2, 2]
    moved = [m for h, m in transport.assigns if h == "c"]
    assert len(moved) == 2
    for m in moved:
        assert m.agent_blob == b"state-of-" + m.vid.encode() and m.stream == [1, 2, 3, 5, 0, 0]
        assert m.load_cycles == 0.0  # the PT's mirror (the authority), not the +1 the host reported


def test_a_join_during_a_hold_moves_nothing_until_after_it() -> None:
    p, transport = _placement({"a": FakeHost()}, 4)
    _home_all(p)
    transport.hosts["b"] = FakeHost()
    p.host_event("b", True)
    p.apply_host_changes(rebalance=False)
    assert p.load() == {"a": 4, "b": 0} and p.rebalance_due
    p.apply_host_changes()
    assert p.load() == {"a": 2, "b": 2} and not p.rebalance_due


def test_hosts_past_max_hosts_wait_for_a_place_get_no_vehicle_meanwhile_and_past_that_are_refused() -> None:
    p, transport = _placement({"a": FakeHost(), "b": FakeHost()}, 6, max_hosts=3)
    refused: list[tuple[str, str]] = []
    p.refuse = lambda host, why: refused.append((host, why))
    _home_all(p)
    for name in ("c", "d", "e", "f", "g"):  # one host-role session inventing names
        transport.hosts[name] = FakeHost()
        p.host_event(name, True)
    p.apply_host_changes()
    assert p.hosts == ["a", "b", "c"] and sorted(p.load().values()) == [2, 2, 2]
    # at most max_hosts names wait at once (c among them, admitted right after): the rest are refused, counted
    assert p.health.waiting() == ["d", "e"] and [h for h, _ in refused] == ["f", "g"] and "max_hosts" in refused[0][1]
    assert not [h for h, _ in transport.assigns if h in ("d", "e", "f", "g")]
    p.host_event("d", False)  # a waiting host leaving: it waits no more
    p.host_event("a", False)  # an admitted one leaving: the first waiting takes its place
    transport.hosts["a"].token = False
    p.apply_host_changes()
    assert p.hosts == ["b", "c", "e"] and not p.health.waiting() and sorted(p.load().values()) == [2, 2, 2]


def test_new_hosts_are_admitted_at_the_join_rate_in_arrival_order() -> None:
    """A token bucket: join_burst at once, then join_rate_per_s; the rest wait their turn (none is refused)."""
    now = [100.0]
    transport = FakeTransport({})
    p = Placement(_world(2), "run-1", transport, PlacementSettings(join_rate_per_s=2.0, join_burst=3),
                  clock=lambda: now[0])
    names = [f"h{i}" for i in range(8)]
    for name in names:
        transport.hosts[name] = FakeHost()
        p.host_event(name, True)
    p.apply_host_changes()
    assert p.hosts == names[:3] and p.health.waiting() == names[3:]
    now[0] += 0.4  # 0.8 of a token
    p.apply_host_changes()
    assert p.hosts == names[:3]
    now[0] += 0.6  # 2 tokens in all since the burst
    p.apply_host_changes()
    assert p.hosts == sorted(names[:5]) and p.health.waiting() == names[5:]
    now[0] += 100.0  # the bucket refills to join_burst, no further
    p.apply_host_changes()
    assert p.hosts == sorted(names) and not p.health.waiting() and p.health.join_tokens == 0.0


def test_a_leaving_host_hands_its_vehicles_back_with_their_state() -> None:
    p, transport = _placement({"a": FakeHost(token=False), "b": FakeHost()}, 4)
    _home_all(p)
    p.host_event("a", False)
    p.apply_host_changes()
    assert p.load() == {"b": 4}
    assert p.lost_states == 0 and p.restored_states == 0
    assert all(m.agent_blob is not None for h, m in transport.assigns if h == "b" and m.vid in ("veh0000", "veh0002"))


def test_hosts_leaving_together_are_all_asked_for_their_vehicles_before_any_is_placed() -> None:
    """A scale-down: each leaving host waits (on its grace period) only for its own releases, not for the others'
    vehicles to be placed first."""
    p, transport = _placement({"a": FakeHost(token=False), "b": FakeHost(token=False), "c": FakeHost()}, 9)
    _home_all(p)
    calls: list[str] = []
    release_many, assign = transport.release_many, transport.assign
    transport.release_many = lambda host, msgs: calls.append(f"release {host}") or release_many(host, msgs)
    transport.assign = lambda host, msg: calls.append(f"assign {host}") or assign(host, msg)
    for host in ("a", "b"):
        p.host_event(host, False)
    p.apply_host_changes()
    assert calls[:2] == ["release a", "release b"] and set(calls[2:]) == {"assign c"} and len(calls) == 2 + 6
    assert p.load() == {"c": 9} and p.restored_states == 0 and p.lost_states == 0


@pytest.mark.parametrize("late, rounds, restored, asked_per_round", [
    (2, 3, 0, [6, 2]), (5, 3, 0, [6, 5]),  # the late ones answer when asked again (the same answer)
    (6, 3, 6, [6]),  # it answered none: gone, no second round
    (2, 1, 2, [6])])  # no round left
def test_a_leaving_host_that_answers_late_is_asked_again_while_it_answers(late: int, rounds: int, restored: int,
                                                                          asked_per_round: list[int]) -> None:
    """Six vehicles on a leaving host whose first `late` releases miss their timeout (a busy machine): the rest are
    asked again while a round brings some back; what is still missing after `rounds` rounds (or a round that
    brought nothing) restarts from its backup."""
    p, transport = _placement({"a": FakeHost(token=False), "b": FakeHost()}, 12, hand_back_rounds=rounds)
    _home_all(p)
    on_a = sorted(v for v, h in p.host_of.items() if h == "a")
    for vid in on_a:
        p.keep_backup(vid, b"backup")
    transport.hosts["a"].late_releases = late
    asked: list[int] = []
    release_many = transport.release_many
    transport.release_many = lambda host, msgs: asked.append(len(msgs)) or release_many(host, msgs)
    p.host_event("a", False)
    p.apply_host_changes()
    assert p.load() == {"b": 12} and p.restored_states == restored and p.lost_states == 0
    assert asked == asked_per_round  # each round asks only for what is still missing


@pytest.mark.parametrize("events", [[False, True], [False]])
def test_a_token_that_went_and_came_back_changes_nothing(events: list[bool]) -> None:
    """A router restart: every host's token goes, then comes back (its DELETE and PUT in one batch, or the PUT
    not heard yet while the token is there when asked): no vehicle moves."""
    p, transport = _placement({"a": FakeHost(), "b": FakeHost()}, 4)
    _home_all(p)
    before = (dict(p.host_of), len(transport.assigns))
    for host in ("a", "b"):
        for alive in events:
            p.host_event(host, alive)
    p.apply_host_changes()
    assert (dict(p.host_of), len(transport.assigns)) == before and p.hosts == ["a", "b"]


def test_a_failed_host_is_fenced_and_its_vehicles_restart_from_backups() -> None:
    p, transport = _placement({"a": FakeHost(), "b": FakeHost()}, 4)
    _home_all(p)
    on_a = sorted(v for v, h in p.host_of.items() if h == "a")
    p.keep_backup(on_a[0], b"backup")
    transport.hosts["a"].answering = False
    p.host_failed("a")
    assert p.hosts == ["b"] and p.load() == {"b": 4}
    assert transport.hosts["a"].fenced == on_a  # if it wakes up, it finds its vehicles released
    assert p.restored_states == 1 and p.lost_states == len(on_a) - 1
    restarted = {m.vid: m for h, m in transport.assigns if h == "b" and m.vid in on_a}
    assert restarted[on_a[0]].agent_blob == b"backup" and restarted[on_a[1]].agent_blob is None


def test_a_state_no_host_accepts_restarts_fresh_and_is_counted() -> None:
    p, transport = _placement({"a": FakeHost(rejects_blobs=True)}, 1)
    p.home("veh0000", b"bad-blob")
    assert p.host_of == {"veh0000": "a"} and p.lost_states == 1
    assert transport.assigns[-1][1].agent_blob is None


def test_a_busiest_host_that_never_answers_a_release_fails_and_is_fenced() -> None:
    """A rebalance must end when the host giving up a vehicle hangs: asked twice with no answer, it has failed
    (its vehicles restart on the new host from their backups) and every copy it holds is fenced."""
    p, transport = _placement({"a": FakeHost()}, 4)
    _home_all(p)
    p.keep_backup("veh0001", b"backup-1")
    transport.hosts["a"].answering = False
    transport.hosts["b"] = FakeHost()
    p.host_event("b", True)
    p.apply_host_changes()  # must return: the release of the first move is never answered
    assert p.load() == {"b": 4} and p.hosts == ["b"] and sorted(transport.hosts["a"].fenced) == sorted(p.host_of)
    assert p.restored_states == 1 and p.lost_states == 3
    # it wakes up, its fence releases dropped by the router: its token comes back, and before it takes any
    # vehicle every stale copy it holds is released
    transport.hosts["a"].answering = True
    p.host_event("a", True)
    p.apply_host_changes()
    assert transport.hosts["a"].vehicles.keys() <= {v for v, h in p.host_of.items() if h == "a"}
    assert sorted(p.load().values()) == [2, 2] and p.stale == {}


def test_a_late_release_is_answered_again_and_no_copy_outlives_a_failed_assign() -> None:
    """A release whose answer came too late is asked again (the host answers the same Released: the move keeps
    the state); an assign that timed out is fenced on that host, with its own epoch, before the vehicle goes
    elsewhere."""
    p, transport = _placement({"a": FakeHost()}, 4)
    _home_all(p)
    transport.hosts["a"].late_releases = 1  # the first answer misses its timeout
    transport.hosts["b"] = FakeHost()
    p.host_event("b", True)
    p.apply_host_changes()
    assert p.load() == {"a": 2, "b": 2} and p.lost_states == p.restored_states == 0
    first_moved = min(v for v, h in p.host_of.items() if h == "b")
    assert (first_moved, b"state-of-" + first_moved.encode()) in [(m.vid, m.agent_blob) for _, m in transport.assigns]
    transport.hosts["c"] = FakeHost(answering=False)  # joins, then never answers
    p.host_event("c", True)
    p.apply_host_changes()  # a vehicle moves; its assign to c (the idlest) times out, so it goes elsewhere
    assert "c" not in p.host_of.values() and sorted(p.load().values()) == [0, 2, 2]
    [fenced] = transport.hosts["c"].fenced
    assert fenced in p.host_of and p.epoch_of[fenced] > 1  # placed again with a newer epoch than the fenced one


def test_full_hosts_spill_to_one_with_room() -> None:
    p, _ = _placement({"a": FakeHost(capacity=1), "b": FakeHost(capacity=1), "c": FakeHost(capacity=1)}, 3)
    _home_all(p)
    assert p.load() == {"a": 1, "b": 1, "c": 1}


def test_no_host_is_a_bounded_wait_with_a_clear_error() -> None:
    p, _ = _placement({}, 1, host_wait_s=0.1)
    with pytest.raises(TimeoutError, match="no vehicle host came up"):
        p.home("veh0000", None)


def test_a_stop_ends_the_wait_for_hosts() -> None:
    p = Placement(_world(1), "run-1", FakeTransport({}), PlacementSettings(host_wait_s=60), stopping=lambda: True)
    with pytest.raises(InterruptedError):
        p.wait_for_hosts(1)


def test_a_vehicle_that_left_keeps_its_last_state_and_no_backup() -> None:
    p, _ = _placement({"a": FakeHost()}, 2, keep_departed=True)
    _home_all(p)
    p.keep_backup("veh0001", b"b1")
    p.leave("veh0001")
    assert p.departed == {"veh0001": b"state-of-veh0001"} and "veh0001" not in p.backups
    p.keep_backup("veh0001", b"late")  # a backup reply that arrives after the vehicle left is dropped
    assert "veh0001" not in p.backups


def test_a_run_that_saves_no_agents_holds_no_departed_state() -> None:
    p, transport = _placement({"a": FakeHost()}, 2)
    _home_all(p)
    p.leave("veh0001")
    assert p.departed == {} and "veh0001" not in p.host_of and "veh0001" not in transport.hosts["a"].vehicles


@pytest.mark.parametrize("new_host", [FakeHost(answering=False), FakeHost(capacity=1)], ids=["hung", "full"])
def test_rebalancing_ends_when_the_new_host_does_not_take_vehicles(new_host: FakeHost) -> None:
    p, transport = _placement({"a": FakeHost(), "b": FakeHost()}, 6)
    _home_all(p)
    transport.hosts["c"] = new_host
    p.host_event("c", True)
    p.apply_host_changes()  # returns: it does not loop on a host that never accepts
    assert sorted(p.load()) == ["a", "b", "c"] and len(p.host_of) == 6
    assert p.load()["c"] == (0 if not new_host.answering else 1)
    assert sum(p.load().values()) == 6 and p.moved <= 3


def test_a_vehicle_no_host_takes_ends_in_a_clear_error_after_the_bound() -> None:
    p, _ = _placement({"a": FakeHost(capacity=1)}, 2, place_wait_s=0.05)
    p.home("veh0000", None)
    with pytest.raises(TimeoutError, match=r"no host took veh0001 within 0.05 s \(hosts \['a'\]"):
        p.home("veh0001", None)
    assert p.host_of == {"veh0000": "a"}


def test_a_host_that_leaves_an_assign_unanswered_is_passed_over_for_a_while() -> None:
    """A liveliness token with nothing behind it (or a hung host) costs one Assign timeout, not one per vehicle:
    it is offered nothing for `unresponsive_s`, unless no other host is there."""
    p, transport = _placement({"a": FakeHost(), "ghost": FakeHost(answering=False)}, 3)
    _home_all(p)
    assert p.load() == {"a": 3, "ghost": 0} and len(transport.hosts["ghost"].fenced) == 1
    assert p.health.states["ghost"] == "passed_over"
    p.health.passed_over_until["ghost"] = 0.0  # its time is over: offered again (and fenced again)
    p.leave("veh0002")
    p.world.fleet.add("veh0009", 9, 1e9, 0.0, 1.0, None)
    p.home("veh0009", None)
    assert p.host_of["veh0009"] == "a" and len(transport.hosts["ghost"].fenced) == 2


def test_the_checkpoints_copies_come_from_every_host_a_window_at_a_time_and_leave_the_vehicles() -> None:
    p, transport = _placement({"a": FakeHost(), "b": FakeHost()}, 5)
    _home_all(p)
    asked: list[int] = []
    release_many = transport.release_many
    transport.release_many = lambda host, msgs: asked.append(len(msgs)) or release_many(host, msgs)
    copies = p.copies(window=2)
    assert sorted(copies) == p.world.fleet.ids and asked == [2, 1, 2]  # a: 3 vehicles, b: 2
    assert p.load() == {"a": 3, "b": 2} and all(copies[v].agent_blob == b"state-of-" + v.encode() for v in copies)
    transport.hosts["b"].answering = False
    with pytest.raises(RemoteError, match="b did not hand over a copy of veh0001"):
        p.copies(window=2)
    assert p.load() == {"a": 3, "b": 2}  # nothing moved: the checkpoint is only skipped


def test_a_resumed_pts_assigns_carry_its_incarnation() -> None:
    p, transport = _placement({"a": FakeHost()}, 1)
    p.incarnation = 2
    p.home("veh0000", b"blob", stream=[1, 2, 3, 5, 0, 0])
    assert transport.assigns[0][1].incarnation == 2 and transport.assigns[0][1].stream == [1, 2, 3, 5, 0, 0]
