"""Every key expression of a TwinLoop deployment (the table is in proto/README.md)."""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "twinloop"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def is_chunk(name: str) -> bool:
    """Whether `name` can stand in a key expression as one chunk (check_chunk's rule, as a test)."""
    return _CHUNK.match(name) is not None


def check_chunk(name: str, what: str) -> str:
    """Ids go into key expressions: one non-empty chunk without wildcards or separators."""
    if not is_chunk(name):
        raise ValueError(f"{what} {name!r} must match [A-Za-z0-9_.-]+")
    return name


INSTANCE_AT = {"host": (3,), "rsu": (3,), "agent": (3,), "alive": (4,), "claim": (4, 5)}  # kind -> name positions


def key_shape(key: str) -> str:
    """`key` with the names of instances (a host, an RSU, an agent, a token's or claim's name and session)
    replaced by `*`: twinloop/d/host/h1/decide -> twinloop/d/host/*/decide. What a reject counter past its cap
    counts a key under, so that invented names still tell which kind of key they came on."""
    parts = key.split("/")
    for i in INSTANCE_AT.get(parts[2], ()) if len(parts) > 2 else ():
        if i < len(parts):
            parts[i] = "*"
    return "/".join(parts)


@dataclass(frozen=True)
class Keys:
    deployment: str = "default"

    def __post_init__(self) -> None:
        check_chunk(self.deployment, "deployment")

    @property
    def root(self) -> str:
        return f"{ROOT}/{self.deployment}"

    # --- physical twin simulator ----------------------------------------------------------------
    @property
    def pt_scenario(self) -> str:  # queryable: the run's resolved scenario, seed and method
        return f"{self.root}/pt/scenario"

    @property
    def pt_clock(self) -> str:  # publication, every tick
        return f"{self.root}/pt/clock"

    @property
    def pt_phase(self) -> str:  # publication, when the scenario's phase changes (never read by the detector)
        return f"{self.root}/pt/phase"

    @property
    def pt_control(self) -> str:  # queryable: hold_at / resume / status / stop
        return f"{self.root}/pt/control"

    @property
    def pt_fleet(self) -> str:  # publication (droppable), at most a few times a wall second: vehicle positions
        return f"{self.root}/pt/fleet"

    @property
    def pt_held(self) -> str:  # publication: the PT reached a hold tick and waits
        return f"{self.root}/pt/held"

    @property
    def pt_snapshot(self) -> str:  # queryable: the world part of Phi (consistent while held)
        return f"{self.root}/pt/snapshot"

    @property
    def pt_done(self) -> str:  # publication: the run reached its end
        return f"{self.root}/pt/done"

    @property
    def metrics_tasks(self) -> str:  # publication: the tasks completed in one tick
        return f"{self.root}/metrics/tasks"

    # --- RSUs -----------------------------------------------------------------------------------
    def rsu(self, server: int | str) -> str:
        return f"{self.root}/rsu/{check_chunk(str(server), 'server')}"

    def rsu_status(self, server: int | str) -> str:  # queryable: (f_j, L_j) drained to a tick
        return f"{self.rsu(server)}/status"

    def rsu_offload(self, server: int | str) -> str:  # queryable: accept a tick's offloads, in order
        return f"{self.rsu(server)}/offload"

    def rsu_event(self, server: int | str) -> str:  # queryable: infrastructure change (rate) from a tick on
        return f"{self.rsu(server)}/event"

    def rsu_restore(self, server: int | str) -> str:  # queryable: take up the PT's mirror of the queue
        return f"{self.rsu(server)}/restore"

    # --- vehicle hosts and agents ---------------------------------------------------------------
    def host(self, host: str) -> str:
        return f"{self.root}/host/{check_chunk(host, 'host id')}"

    def host_assign(self, host: str) -> str:  # queryable: take a vehicle (with its agent state)
        return f"{self.host(host)}/assign"

    def host_release(self, host: str) -> str:  # queryable: hand a vehicle back (returns its agent state)
        return f"{self.host(host)}/release"

    def host_decide(self, host: str) -> str:  # queryable: decide this tick's tasks of the host's vehicles
        return f"{self.host(host)}/decide"

    def host_outcome(self, host: str) -> str:  # queryable: latencies -> rewards -> learn
        return f"{self.host(host)}/outcome"

    def agent_state(self, vid: str) -> str:  # queryable: GET the agent blob; GET with a blob payload sets it
        return f"{self.root}/agent/{check_chunk(vid, 'vehicle id')}/state"

    @property
    def agent_state_all(self) -> str:
        return f"{self.root}/agent/*/state"

    # --- digital twin ---------------------------------------------------------------------------
    def twin(self, op: str) -> str:  # queryables: snapshot, train, sync, cancel, status; whatif(_result, _cancel)
        return f"{self.root}/twin/{op}"

    @property
    def twin_progress(self) -> str:  # publication: training progress
        return f"{self.root}/twin/progress"

    # --- benchmarks -------------------------------------------------------------------------------
    def bench_echo(self, index: int) -> str:  # queryable: replies with its query's payload (`twinloop bench zenoh_floor`)
        return f"{self.root}/bench/echo/{index}"

    # --- presence (liveliness tokens) -----------------------------------------------------------
    def alive(self, role: str, name: str) -> str:
        return f"{self.root}/alive/{role}/{check_chunk(name, role)}"

    def alive_all(self, role: str) -> str:
        return f"{self.root}/alive/{role}/*"

    # --- who answers for a host or an RSU (liveliness tokens: services.common.Repliers) -----------------
    def claim(self, role: str, name: str, zid: str) -> str:  # session `zid` answers under host/<h> or rsu/<j>
        return f"{self.root}/claim/{role}/{check_chunk(name, role)}/{check_chunk(zid, 'session id')}"

    def claims(self, role: str) -> str:
        return f"{self.root}/claim/{role}/*/*"

    def claimed(self, key: str) -> tuple[str, str]:
        """(the key prefix a claim answers for, e.g. twinloop/<d>/host/<h>, the claiming session's zid); ValueError
        for a key that is not a claim of one name by one session (a token may be declared with wildcards)."""
        parts = key.removeprefix(f"{self.root}/claim/").split("/")
        if len(parts) != 3 or not all(is_chunk(p) for p in parts):
            raise ValueError(f"{key!r} is not {self.root}/claim/<role>/<name>/<zid>")
        role, name, zid = parts
        return f"{self.root}/{role}/{name}", zid
