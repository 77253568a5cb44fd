"""run.json: one schema for what every run wrote, whichever engine ran it (`RunManifest`).

`twinloop experiment` writes one for its grid (both engines); the orchestrator writes one for the services run it
recorded, the same header and one entry in `runs`, with what only a deployment has under `services` (its twin jobs
as REST shows them, the ledger, the PT's counters, the reject counts, the detector). Each twin job that synced is
one `TwinJobRecord` in its run's entry, the same fields in both engines. Readers of older files (kept results)
read them as plain JSON: the schema is checked where a file is written.
"""

from __future__ import annotations

import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from twinloop import __version__
from twinloop.methods import MethodSpec
from twinloop.scenario import Scenario
from twinloop.world import (
    STREAM_AGENT,
    STREAM_MENTOR,
    STREAM_OUTAGE,
    STREAM_SUMO,
    STREAM_TWIN,
    STREAM_VEHICLE,
)

MANIFEST_VERSION = 1
RANDOM_STREAMS = {
    "derivation": "numpy SeedSequence([seed, stream, *key]) -> 63-bit seed (twinloop.world.stream_seed)",
    "streams": {"sumo": STREAM_SUMO, "vehicle (local rate + tasks), key = vehicle number": STREAM_VEHICLE,
                "agent (init, Boltzmann, replay), key = vehicle number": STREAM_AGENT,
                "twin, key = trigger / scenario (a job's prediction: 2^16; a what-if: 2^16 + 1)": STREAM_TWIN,
                "newcomer mentor": STREAM_MENTOR,
                "unannounced RSU outages": STREAM_OUTAGE},
}


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TwinScenarioRecord(Strict):
    """One what-if scenario of a twin job (`twin.TwinScenarioStats`)."""

    name: str
    factors: dict[str, float]
    sim_s: float
    wall_s: float
    tasks: int
    mean_latency_s: float | None = Field(description="None: no task completed in it")
    learning: dict[str, float] = Field(default_factory=dict, description="its learning steps (twinloop.curves): "
                                       "their number, each statistic's mean over them, the mean reward")


class TwinJobRecord(Strict):
    """A twin job that synced: what it trained."""

    job_id: str
    trigger: int = Field(description="the run's accepted triggers before it (its seed's index)")
    sim_s: float = Field(description="simulated seconds trained, every scenario together")
    wall_s: float = Field(description="wall seconds of training")
    scenarios: list[TwinScenarioRecord]
    estimates: dict[str, dict | list[str]] = Field(
        default_factory=dict, description="an estimated twin's parameters at its snapshot: per parameter the "
        "estimate, the truth and the relative error; `priors`: those that fell back to their prior")
    prediction: dict[str, float | int] = Field(
        default_factory=dict, description="the latency it predicts for the window after its sync "
        "(twinloop.twin.predict: window_s, tasks, mean, p90, p99)")


class RunEntry(Strict):
    """One (method, seed) run."""

    method: str
    seed: int
    wall_s: float
    tasks: int
    events: list[dict] = Field(description="the twin protocol's events (twinloop.protocol.TwinEvent.record)")
    twin: list[TwinJobRecord]
    reported: bool = True
    why: str | None = Field(None, description="why a run is not reported (an Offline run's source)")
    learning: dict[str, dict[str, int | float]] = Field(
        default_factory=dict, description="per phase, the physical agents' learning steps (twinloop.curves): "
        "their number, each statistic's mean over them, the mean reward")


class ServicesRecord(Strict):
    """What only a deployment's run has (the orchestrator's record of it)."""

    label: str
    jobs: list[dict] = Field(description="every twin job as REST /api/v1/twin/jobs shows it")
    detector: dict | None
    rejected_payloads: dict[str, int]
    ledger: dict
    incomplete: str | None
    replayed_ticks: int
    pt: dict | None = Field(description="the PT's status at its end (counters, holds)")


class RunManifest(Strict):
    manifest_version: Literal[1] = MANIFEST_VERSION
    command: list[str]
    scenario: str
    engine: str = Field(description="the run engine's name (twinloop.engines entry points: inprocess, services, ...)")
    executor: str
    failed_runs: list[dict]
    time_scale: float
    overrides: dict
    resolved_scenario: dict
    methods: list[dict]
    seeds: list[int]
    offline_sources: dict[str, int]
    random_streams: dict = RANDOM_STREAMS
    versions: dict[str, str]
    commit: str
    platform: str
    wall_s_total: float
    runs: list[RunEntry]
    outputs: list[str]
    services: ServicesRecord | None = None


def source_commit() -> str:
    """The git commit of this checkout (short), or "unknown" outside a git checkout."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "twinloop": __version__}
    for name in ("numpy", "torch", "eclipse-sumo", "libsumo", "eclipse-zenoh", "msgpack", "pydantic"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def manifest(**fields) -> RunManifest:
    """A manifest of this process and checkout (command, versions, commit, platform) with `fields`."""
    return RunManifest(command=sys.argv, versions=package_versions(), commit=source_commit(),
                       platform=platform.platform(), **fields)


def method_entry(spec: MethodSpec) -> dict:
    """A method as run.json lists it: its name, label and every setting of its spec."""
    return {"name": spec.name, "label": spec.label, **{k: v for k, v in spec.__dict__.items() if k != "name"}}


def one_run(sc: Scenario, spec: MethodSpec, seed: int, time_scale: float, wall_s: float, tasks: int,
            events: list[dict], twin: list[TwinJobRecord], services: ServicesRecord, outputs: list[str],
            learning: dict[str, dict[str, int | float]] | None = None) -> RunManifest:
    """The manifest of one services run (the orchestrator's): `sc` as it ran (shrunk by `time_scale`)."""
    return manifest(
        scenario=sc.name.removesuffix(f"@{time_scale:g}"), engine="services", executor="deployment", failed_runs=[],
        time_scale=time_scale, overrides={}, resolved_scenario=sc.model_dump(mode="json"),
        methods=[method_entry(spec)], seeds=[seed], offline_sources={}, wall_s_total=wall_s,
        runs=[RunEntry(method=spec.name, seed=seed, wall_s=wall_s, tasks=tasks, events=events, twin=twin,
                       learning=learning or {})],
        outputs=outputs, services=services)
