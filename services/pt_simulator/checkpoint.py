"""The PT's checkpoint: its world and every agent between two ticks, in one file, so a PT that dies can be started
again and resume its run (the same run id) from there instead of starting a new one.

What a checkpoint holds: the run (RunInfo) and how many times it was resumed (its incarnation), the world as
`World.capture` gives it (clock, fleet, streams, the queues decisions filled), the PT's own state (holds armed,
the temperature override, its counters), and every present vehicle's agent as its host held it at that tick
(state blob and random stream, asked with `Release.keep`). SUMO is not in it: a resumed world simulates its ticks
again from the seed (`World.replay_to`). The file is replaced atomically (written aside, fsynced, renamed), so a
PT killed while writing leaves the previous checkpoint whole.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import msgpack

from proto import ProtoError, decode, encode
from proto.messages import Hold, RunInfo
from twinloop.world import ResumeError, WorldState

FILE = "pt-checkpoint.msgpack"
FORMAT = 1  # this layout; a checkpoint of another layout is refused (ResumeError), never half-read


@dataclass
class AgentCopy:
    """One vehicle's agent at the checkpoint's tick: its state blob (None for a policy without one) and stream."""

    blob: bytes | None
    stream: list[int] | None


@dataclass
class PtCheckpoint:
    info: RunInfo
    incarnation: int
    world: WorldState
    holds: list[tuple[float, Hold]]
    temperature: float | None
    next_backup_t: float
    counters: dict[str, int]  # the PT's run counters (late decisions, agent states lost and restored, ...)
    agents: dict[str, AgentCopy]
    departed: dict[str, bytes] = field(default_factory=dict)  # departed vehicles' last agents (--save-agents)

    def to_bytes(self) -> bytes:
        return msgpack.packb({
            "format": FORMAT, "info": encode(self.info), "incarnation": self.incarnation,
            "world": asdict(self.world), "holds": [[t, encode(h)] for t, h in self.holds],
            "temperature": self.temperature, "next_backup_t": self.next_backup_t, "counters": self.counters,
            "agents": {vid: [a.blob, a.stream] for vid, a in self.agents.items()}, "departed": self.departed,
        }, use_bin_type=True)  # fmt: skip

    @classmethod
    def from_bytes(cls, data: bytes) -> PtCheckpoint:
        try:
            raw = msgpack.unpackb(data, raw=False, strict_map_key=False)
            if raw.get("format") != FORMAT:
                raise ResumeError(f"checkpoint format {raw.get('format')!r}, this PT reads format {FORMAT}")
            return cls(info=decode(raw["info"], RunInfo), incarnation=int(raw["incarnation"]),
                       world=WorldState(**raw["world"]), holds=[(float(t), decode(h, Hold)) for t, h in raw["holds"]],
                       temperature=raw["temperature"], next_backup_t=float(raw["next_backup_t"]),
                       counters={k: int(v) for k, v in raw["counters"].items()},
                       agents={vid: AgentCopy(blob, stream) for vid, (blob, stream) in raw["agents"].items()},
                       departed=dict(raw["departed"]))
        except ResumeError:
            raise
        except (ProtoError, ValueError, TypeError, KeyError, msgpack.UnpackException) as exc:
            raise ResumeError(f"the checkpoint cannot be read: {exc}") from None


def checkpoint_path(directory: str | Path) -> Path:
    return Path(directory) / FILE


def write_checkpoint(directory: str | Path, checkpoint: PtCheckpoint) -> int:
    """Replace the checkpoint in `directory` whole; its size in bytes."""
    path = checkpoint_path(directory)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = checkpoint.to_bytes()
    aside = path.with_suffix(".tmp")
    with open(aside, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(aside, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself survives a crash of the machine
    finally:
        os.close(dir_fd)
    return len(data)


def read_checkpoint(directory: str | Path) -> PtCheckpoint | None:
    """The checkpoint in `directory`, None when there is none; ResumeError when it cannot be read."""
    path = checkpoint_path(directory)
    if not path.exists():
        return None
    return PtCheckpoint.from_bytes(path.read_bytes())


def remove_checkpoint(directory: str | Path) -> None:
    """The run is over (complete, or ended with its reason): a PT started next begins a new run."""
    checkpoint_path(directory).unlink(missing_ok=True)
