"""services/pt_simulator/checkpoint.py: the PT's checkpoint file (round trip, atomic replacement, refusals)."""

from __future__ import annotations

from pathlib import Path

import msgpack
import pytest

from proto.messages import Hold, RunInfo
from services.pt_simulator.checkpoint import (
    AgentCopy,
    PtCheckpoint,
    checkpoint_path,
    read_checkpoint,
    remove_checkpoint,
    write_checkpoint,
)
from twinloop.world import ResumeError, WorldState


def _checkpoint(incarnation: int = 0) -> PtCheckpoint:
    world = WorldState(tick=40, t=20.0, phase=0, task_counter=95, vehicle_counter=3, server_rate=[2e9, 3e9],
                       server_load=[1e9, 0.0], vids=["veh0000", "veh0002"], numbers=[0, 2], rates=[1e9, 8e8],
                       loads=[0.0, 5e8], next_task=[20.4, 21.0], streams=[[2**63 + 1, 2, 3, 5, 0, 0], [7, 8, 9, 11, 1, 4]])
    return PtCheckpoint(
        info=RunInfo(deployment="d", run_id="run-1", scenario={"name": "s"}, seed=3), incarnation=incarnation,
        world=world, holds=[(30.0, Hold(kind="scheduled", hold_id="o1.1")), (31.5, Hold(kind="sync", hold_id="o1.2", job_id="scheduled-1"))],
        temperature=None, next_backup_t=25.0, counters={"late_decisions": 2, "rsu_restores": 1},
        agents={"veh0000": AgentCopy(b"blob-0", [1, 2, 3, 5, 0, 0]), "veh0002": AgentCopy(None, [1, 2, 3, 7, 0, 0])},
        departed={"veh0001": b"blob-1"},
    )  # fmt: skip


def test_a_checkpoint_reads_back_as_it_was_written(tmp_path: Path) -> None:
    assert read_checkpoint(tmp_path) is None  # none yet: a PT starts a new run
    size = write_checkpoint(tmp_path / "pt", _checkpoint())
    assert read_checkpoint(tmp_path / "pt") == _checkpoint() and size == checkpoint_path(tmp_path / "pt").stat().st_size
    write_checkpoint(tmp_path / "pt", _checkpoint(incarnation=1))  # replaced whole
    assert read_checkpoint(tmp_path / "pt").incarnation == 1
    assert [p.name for p in (tmp_path / "pt").iterdir()] == ["pt-checkpoint.msgpack"]  # nothing left aside
    remove_checkpoint(tmp_path / "pt")
    remove_checkpoint(tmp_path / "pt")  # gone already: nothing to do
    assert read_checkpoint(tmp_path / "pt") is None


@pytest.mark.parametrize("damage", ["truncated", "other format", "not msgpack", "a field missing"])
def test_a_checkpoint_that_cannot_be_read_is_refused_whole(tmp_path: Path, damage: str) -> None:
    data = _checkpoint().to_bytes()
    raw = msgpack.unpackb(data, raw=False, strict_map_key=False)
    if damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "other format":
        data = msgpack.packb({**raw, "format": 99}, use_bin_type=True)
    elif damage == "not msgpack":
        data = b"\xc1" * 10
    else:
        del raw["world"]["streams"]
        data = msgpack.packb(raw, use_bin_type=True)
    checkpoint_path(tmp_path).write_bytes(data)
    with pytest.raises(ResumeError, match="format 99" if damage == "other format" else "cannot be read"):
        read_checkpoint(tmp_path)
