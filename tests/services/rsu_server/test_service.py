"""services/rsu_server/service.py: its settings and its answers (restore first, epochs; the queue itself is the
core's ServerQueue: tests/core/test_servers.py; the process on the bus and its restart: tests/services/test_stack.py)."""

from __future__ import annotations

import pytest

from proto.messages import Ack, OffloadRequest, OffloadTask, RsuEvent, RsuRestore, RsuStatus, RsuStatusRequest
from services.rsu_server.service import RsuServer, RsuSettings
from twinloop.servers import ServerInputError, ServerQueue


def test_settings_name_one_rsu_or_all_of_them() -> None:
    one = RsuSettings.parse(["--server", "3", "--deployment", "d1"])
    assert one.server == 3 and one.deployment == "d1" and one.child_stop_s > 0
    assert RsuSettings.parse(["--all"]).server is None
    with pytest.raises(SystemExit):
        RsuSettings.parse([])  # one of --server / --all is required
    with pytest.raises(SystemExit):
        RsuSettings.parse(["--server", "1", "--all"])


def _rsu() -> RsuServer:
    return RsuServer(ServerQueue(2, 2e9, 0.5, last_tick=100))


def _offload(epoch: int, tick: int, task_id: int = 1) -> OffloadRequest:
    return OffloadRequest(epoch=epoch, tick=tick, tasks=[OffloadTask(vid="v1", task_id=task_id, demand_cycles=1e9)])


def test_an_rsu_process_answers_nothing_before_the_pt_restores_it() -> None:
    rsu = _rsu()
    for call, msg in ((rsu.offload, _offload(1, 1)), (rsu.status, RsuStatusRequest(tick=1)),
                      (rsu.event, RsuEvent(epoch=1, tick=2, rate_hz=1e9))):
        with pytest.raises(ServerInputError, match="not restored yet"):
            call(msg)
    assert rsu.queue.tick == 0 and rsu.queue.load == 0.0 and rsu.queue.events == {}
    assert rsu.restore(RsuRestore(run_id="run-1", epoch=1, tick=4, rate_hz=3e9, load_cycles=6e9)) == Ack(ok=True)
    assert rsu.status(RsuStatusRequest(tick=4)) == RsuStatus(server=2, tick=4, rate_hz=3e9, load_cycles=6e9)


def test_requests_for_another_epoch_and_stale_restores_are_refused_and_change_nothing() -> None:
    rsu = _rsu()
    rsu.restore(RsuRestore(run_id="run-1", epoch=3, tick=4, rate_hz=2e9, load_cycles=1e9))
    with pytest.raises(ServerInputError, match="epoch 2: this RSU process holds epoch 3"):
        rsu.offload(_offload(2, 5))  # meant for the copy the PT gave up on
    with pytest.raises(ServerInputError, match="epoch 4: this RSU process holds epoch 3"):
        rsu.event(RsuEvent(epoch=4, tick=6, rate_hz=1e9))
    with pytest.raises(ServerInputError, match="restore of epoch 3: already at epoch 3"):
        rsu.restore(RsuRestore(run_id="run-1", epoch=3, tick=9, rate_hz=1e9, load_cycles=0.0))
    assert (rsu.queue.tick, rsu.queue.load, rsu.queue.events) == (4, 1e9, {})
    reply = rsu.offload(_offload(3, 5))
    assert reply.tick == 5 and reply.results[0].compute_s == (1e9 - 0.5 * 2e9 + 1e9) / 2e9


def test_a_restore_of_a_new_run_starts_its_epochs_again() -> None:
    """A PT restarted under compose starts a new run: its first restore (epoch 1) is taken, never refused as
    older than the last run's epochs."""
    rsu = _rsu()
    rsu.restore(RsuRestore(run_id="run-1", epoch=7, tick=40, rate_hz=2e9, load_cycles=5e9))
    rsu.restore(RsuRestore(run_id="run-2", epoch=1, tick=0, rate_hz=2e9, load_cycles=0.0))
    assert (rsu.run_id, rsu.epoch, rsu.queue.tick, rsu.queue.load) == ("run-2", 1, 0, 0.0)


def test_a_status_read_never_advances_the_queue() -> None:
    """A status for the run's last tick (a hostile or mistaken reader) answers the state the queue would have
    there, and the PT's next offload and rate change still land: nothing drained."""
    rsu = _rsu()
    rsu.restore(RsuRestore(run_id="run-1", epoch=1, tick=4, rate_hz=2e9, load_cycles=3e9))
    rsu.event(RsuEvent(epoch=1, tick=6, rate_hz=1e9))
    far = rsu.status(RsuStatusRequest(tick=rsu.queue.last_tick))
    assert far.tick == rsu.queue.last_tick and far.rate_hz == 1e9 and far.load_cycles == 0.0
    assert (rsu.queue.tick, rsu.queue.load, rsu.queue.events) == (4, 3e9, {6: 1e9})
    assert rsu.status(RsuStatusRequest(tick=5)).load_cycles == 3e9 - 0.5 * 2e9
    reply = rsu.offload(_offload(1, 5))  # not "in the past"
    assert reply.tick == 5 and reply.results[0].compute_s == (3e9 - 0.5 * 2e9 + 1e9) / 2e9


def test_a_restore_of_a_resumed_pt_starts_its_epochs_again_and_an_earlier_incarnation_is_refused() -> None:
    """A PT resumed from its checkpoint (the run's next incarnation) restores at the checkpoint's tick, before
    the RSU's own, with epoch 1; a restore of the incarnation before is refused and changes nothing."""
    rsu = _rsu()
    rsu.restore(RsuRestore(run_id="run-1", epoch=4, tick=40, rate_hz=2e9, load_cycles=5e9))
    rsu.restore(RsuRestore(run_id="run-1", incarnation=1, epoch=1, tick=30, rate_hz=2e9, load_cycles=3e9))
    assert (rsu.incarnation, rsu.epoch, rsu.queue.tick, rsu.queue.load) == (1, 1, 30, 3e9)
    with pytest.raises(ServerInputError, match="restore of incarnation 0: already at 1"):
        rsu.restore(RsuRestore(run_id="run-1", epoch=5, tick=41, rate_hz=2e9, load_cycles=0.0))
    assert (rsu.incarnation, rsu.epoch, rsu.queue.tick) == (1, 1, 30)


def test_the_supervisor_gives_each_rsu_process_its_own_identity(monkeypatch, tmp_path) -> None:
    from services.rsu_server.service import child_environments

    monkeypatch.delenv("TWINLOOP_ZENOH_USER", raising=False)
    assert all("TWINLOOP_ZENOH_PASSWORD" not in env for env in child_environments(2))  # an open bus: nothing
    passwords = tmp_path / "rsu-passwords"
    passwords.write_text("rsu0:zero\nrsu1:one\n")
    monkeypatch.setenv("TWINLOOP_ZENOH_USER", "rsu")
    monkeypatch.setenv("TWINLOOP_ZENOH_PASSWORD_FILE", str(tmp_path / "rsu"))
    with pytest.raises(SystemExit, match="needs TWINLOOP_ZENOH_RSU_PASSWORDS_FILE"):
        child_environments(2)
    monkeypatch.setenv("TWINLOOP_ZENOH_RSU_PASSWORDS_FILE", str(passwords))
    envs = child_environments(2)
    assert [(e["TWINLOOP_ZENOH_USER"], e["TWINLOOP_ZENOH_PASSWORD"]) for e in envs] == [("rsu0", "zero"), ("rsu1", "one")]
    assert not any("TWINLOOP_ZENOH_PASSWORD_FILE" in e or "TWINLOOP_ZENOH_RSU_PASSWORDS_FILE" in e for e in envs)
    with pytest.raises(SystemExit, match="the scenario has 3 RSUs; .* no credentials for rsu2"):
        child_environments(3)
