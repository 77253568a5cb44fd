"""services/pt_simulator/service.py without a bus: its settings and its control requests (the tick itself is the
core's: tests/core/test_tick.py; the PT on the bus: tests/services/test_stack.py)."""

from __future__ import annotations

import json
import threading
from types import SimpleNamespace

import pytest
import zenoh

from proto import decode
from proto.messages import Control, Done, Hold, RunInfo
from services.pt_simulator.checkpoint import PtCheckpoint, checkpoint_path, read_checkpoint, write_checkpoint
from services.pt_simulator.lease import HoldLease
from services.pt_simulator.service import NotInHold, PhysicalTwin, PtSettings, main, resume
from twinloop.tick import TickTiming
from twinloop.world import ResumeError, WorldState


def _pt() -> SimpleNamespace:
    return SimpleNamespace(holds=[], held_at=[], loop=SimpleNamespace(temperature=None), lease=HoldLease(),
                           svc=SimpleNamespace(stop=threading.Event()))


def test_settings_from_flags_and_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    s = PtSettings.parse(["--seed", "4", "--clock", "realtime", "--speed", "2", "--no-learning", "--backup-every-s",
                          "30", "--min-hosts", "3", "--placement.max-hosts", "9", "--sides.rsu-restart-s", "4"])
    assert (s.seed, s.clock, s.speed, s.learning, s.backup_every_s, s.min_hosts) == (4, "realtime", 2.0, False, 30.0, 3)
    assert s.sides.host_s > s.sides.release_s > 0 and s.placement.host_wait_s > 0
    assert s.placement.max_hosts == 9 and PtSettings.parse([]).placement.max_hosts == 256
    assert s.sides.rsu_restart_s == 4.0 and PtSettings.parse([]).sides.rsu_restart_s == 30.0
    monkeypatch.setenv("TWINLOOP_SIDES__HOST_S", "7")  # a nested one from the environment, the rest kept
    monkeypatch.setenv("TWINLOOP_CLOCK", "realtime")
    s = PtSettings.parse(["--clock", "lockstep"])  # a flag wins over the environment
    assert (s.sides.host_s, s.sides.rsu_s, s.clock) == (7.0, 60.0, "lockstep")
    for bad in (["--clock", "wall"], ["--speed", "0"], ["--preset-as-reference"], ["--sides.rsu-restore-s", "40"]):
        with pytest.raises(SystemExit):
            PtSettings.parse(bad)


@pytest.mark.parametrize("name", ["*", "**", "h 1", "höst", ""])
def test_a_host_token_whose_name_is_no_key_chunk_is_refused_and_counted_never_raised(name: str) -> None:
    """A host-role session declared alive/host/* and the PT died at its next placement (Keys.host raised)."""
    rejected, events = [], []
    pt = SimpleNamespace(svc=SimpleNamespace(rejects=SimpleNamespace(reject=lambda k, why: rejected.append((k, why)))),
                         placement=SimpleNamespace(host_event=lambda h, alive: events.append((h, alive))))
    for kind in (zenoh.SampleKind.PUT, zenoh.SampleKind.DELETE):
        PhysicalTwin.on_host_token(pt, SimpleNamespace(key_expr=f"twinloop/d/alive/host/{name}", kind=kind))
    PhysicalTwin.on_host_token(pt, SimpleNamespace(key_expr="twinloop/d/alive/host/host-1.b_2",
                                                   kind=zenoh.SampleKind.PUT))
    assert events == [("host-1.b_2", True)]
    assert [k for k, _ in rejected] == [f"twinloop/d/alive/host/{name}"] * 2 and "key chunk" in rejected[0][1]


def test_holds_are_kept_in_time_then_arming_order() -> None:
    pt = _pt()
    for t, hold in [(5.0, Hold(kind="sync", hold_id="o.1", job_id="a")), (2.0, Hold(kind="scheduled", hold_id="o.2")),
                    (5.0, Hold(kind="trigger", hold_id="o.3", job_id="b"))]:
        assert not PhysicalTwin._apply_control(pt, Control(op="hold_at", t=t, hold=hold))
    assert [(t, h.kind) for t, h in pt.holds] == [(2.0, "scheduled"), (5.0, "sync"), (5.0, "trigger")]


def test_control_requests() -> None:
    pt = _pt()
    with pytest.raises(ValueError, match="needs t and hold"):
        PhysicalTwin._apply_control(pt, Control(op="hold_at", t=1.0))
    with pytest.raises(ValueError, match="needs value"):
        PhysicalTwin._apply_control(pt, Control(op="set_temperature"))
    assert pt.holds == [] and pt.loop.temperature is None  # a refused request changed nothing
    assert not PhysicalTwin._apply_control(pt, Control(op="set_temperature", value=0.1))
    assert pt.loop.temperature == 0.1
    with pytest.raises(NotInHold, match="in no hold"):  # a resume names the holds it ends
        PhysicalTwin._apply_control(pt, Control(op="resume", hold_ids=["o.1"]))
    pt.held_at = [Hold(kind="trigger", hold_id="o.1", job_id="j"), Hold(kind="sync", hold_id="o.2", job_id="k")]
    for wrong in ([], ["o.1"], ["o.1", "o.3"]):
        with pytest.raises(NotInHold, match="in o.1, o.2"):
            PhysicalTwin._apply_control(pt, Control(op="resume", hold_ids=wrong))
    assert PhysicalTwin._apply_control(pt, Control(op="resume", hold_ids=["o.2", "o.1"]))
    assert not PhysicalTwin._apply_control(pt, Control(op="status"))
    with pytest.raises(ValueError, match="the PT's own to arm"):
        PhysicalTwin._apply_control(pt, Control(op="hold_at", t=1.0, hold=Hold(kind="start", hold_id="o.9")))
    with pytest.raises(ValueError, match="the PT's own to arm"):
        PhysicalTwin._apply_control(pt, Control(op="hold_at", t=1.0, hold=Hold(kind="trigger", hold_id="pt.9")))
    assert PhysicalTwin._apply_control(pt, Control(op="stop")) and pt.svc.stop.is_set()
    with pytest.raises(ValueError, match="renew needs value"):
        PhysicalTwin._apply_control(pt, Control(op="renew", value=30.0))  # and the holder
    assert not PhysicalTwin._apply_control(pt, Control(op="renew", value=30.0, holder="o"))
    assert list(pt.lease.until) == ["o"] and pt.holds == []


def test_timings_carry_learners_and_how_late_each_tick_ended(tmp_path) -> None:
    timings = [TickTiming(3, 2, 1.0, 2.0, 3.0, 0), TickTiming(9, 1, 1.5, 2.5, 3.5, 4)]
    pt = SimpleNamespace(loop=SimpleNamespace(timings=timings, resyncs=0), agents=SimpleNamespace(late_decisions=1),
                         behind_ms={9: 12.5, 10: 3.0}, run_wall_s=5.0, world=SimpleNamespace(t=5.0, tick=10),
                         sc=SimpleNamespace(step_s=0.5))
    PhysicalTwin.write_timings(pt, str(tmp_path / "t.json"))
    out = json.loads((tmp_path / "t.json").read_text())
    rows = [dict(zip(out["columns"], r, strict=True)) for r in out["rows"]]
    assert [(r["tick"], r["learners"], r["behind_ms"]) for r in rows] == [(3, 0, 0.0), (9, 4, 12.5)]
    assert (out["late_ticks"], out["late_decisions"], out["step_s"]) == (2, 1, 0.5)  # a late tick without tasks too


def _resumable(tmp_path, replay_error: str | None = None) -> tuple[SimpleNamespace, PtCheckpoint, list[Done]]:
    """A PT (its parts resume() touches) and the checkpoint it finds in tmp_path."""
    world = WorldState(tick=40, t=20.0, phase=0, task_counter=95, vehicle_counter=3, server_rate=[2e9],
                       server_load=[0.0], vids=[], numbers=[], rates=[], loads=[], next_task=[], streams=[])
    info = RunInfo(deployment="d", run_id="run-1", scenario={"name": "s"}, seed=3)
    cp = PtCheckpoint(info=info, incarnation=1, world=world, holds=[], temperature=None, next_backup_t=0.0,
                      counters={}, agents={})
    write_checkpoint(tmp_path, cp)
    published: list[Done] = []

    def replay_to(state: WorldState) -> None:
        if replay_error:
            raise ResumeError(replay_error)

    pt = SimpleNamespace(info=info, incomplete=None, done=False, incarnation=0,
                         settings=SimpleNamespace(checkpoint_dir=str(tmp_path)),
                         world=SimpleNamespace(tick=0, t=0.0, task_counter=0, replay_to=replay_to),
                         done_pub=SimpleNamespace(put=lambda blob: published.append(decode(blob, Done))),
                         _status=lambda: None, failed_tasks=lambda: [])
    pt.take_up = lambda checkpoint: setattr(pt, "incarnation", checkpoint.incarnation + 1)
    return pt, cp, published


def test_a_resumed_pt_records_its_incarnation_before_anything_else(tmp_path) -> None:
    pt, cp, published = _resumable(tmp_path)
    assert resume(pt, cp, cp.info.model_copy(update={"run_id": "drawn-anew"}))
    assert pt.incarnation == 2 and read_checkpoint(tmp_path).incarnation == 2 and published == []


@pytest.mark.parametrize("why", ["other settings", "no replay"])
def test_a_resume_that_is_impossible_ends_the_checkpoints_run_incomplete_and_removes_it(tmp_path, why) -> None:
    pt, cp, published = _resumable(tmp_path, replay_error="the replay differs" if why == "no replay" else None)
    configured = cp.info.model_copy(update={"seed": 4} if why == "other settings" else {})
    assert not resume(pt, cp, configured)
    assert [(d.run_id, d.incomplete) for d in published] == [("run-1", pt.incomplete)]
    assert pt.incomplete.startswith("the PT could not resume from its checkpoint at tick 40: ")
    assert ("other settings" if why == "other settings" else "the replay differs") in pt.incomplete
    assert read_checkpoint(tmp_path) is None  # never a loop: the next PT starts a new run


def test_an_unreadable_checkpoint_is_moved_aside_and_no_run_starts(tmp_path) -> None:
    checkpoint_path(tmp_path).write_bytes(b"not a checkpoint")
    assert main(["--checkpoint-dir", str(tmp_path), "--time-scale", "0.02"]) == 0
    assert not checkpoint_path(tmp_path).exists()
    assert checkpoint_path(tmp_path).with_suffix(".unreadable").read_bytes() == b"not a checkpoint"
