"""`twinloop experiment --engine services`: each (method, seed) on a fresh lockstep stack of processes.

Registered as `services` under the `twinloop.engines` entry-point group (pyproject.toml). The run's records come
from the orchestrator's REST API while the stack is still up, as the same MethodResult the in-process engine
returns (a test checks them task by task).
"""

from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

from services.common import refuse_unsupported
from services.launcher import Stack, StackConfig, free_port
from services.orchestrator.views import JobView, synced_twin_jobs
from twinloop.inprocess import MethodResult
from twinloop.methods import MethodSpec
from twinloop.offline import online_checkpoint, source_seed
from twinloop.plugins import RunEngine, RunRequest
from twinloop.protocol import TwinEvent
from twinloop.records import task_record
from twinloop.scenario import Scenario

if TYPE_CHECKING:
    from collections.abc import Callable

CLOCK_EVERY_S = 1.0  # how often the progress display asks the orchestrator for the PT's clock


def _clock_reporter(stack: Stack, progress: Callable[[float], None]) -> Callable[[], None]:
    """A step for Stack.wait_for that passes the PT's clock (REST status) to `progress`, at most once a second."""
    asked = [-math.inf]

    def step() -> None:
        if time.monotonic() - asked[0] < CLOCK_EVERY_S:
            return
        asked[0] = time.monotonic()
        # the orchestrator not up yet, or its PT between answers (an error status): the display waits for the next look
        with contextlib.suppress(OSError, ValueError, KeyError):
            progress(float(stack.rest("/api/v1/status", timeout_s=CLOCK_EVERY_S)["clock"]["t"]))

    return step


def run_on_services(scenario: str, sc: Scenario, spec: MethodSpec, seed: int, time_scale: float, ckpt: Path,
                    work: Path, vehicle_hosts: int = 2, timeout_s: float = 7200.0,
                    backup_every_s: float = 0.0, late_host_at_s: float | None = None,
                    progress: Callable[[float], None] | None = None) -> MethodResult:
    """One (method, seed) over the whole Zenoh stack in lockstep; the same MethodResult as in-process.
    late_host_at_s: one more vehicle host joins once the run's clock passes this simulated time, so that
    vehicles move between hosts mid-run (which must not change a single result). progress: given the PT's
    simulated time while the run goes on."""
    refuse_unsupported(sc)
    run_dir = work / f"{spec.name}-seed{seed}"
    cfg = StackConfig(
        scenario=scenario, time_scale=time_scale, seed=seed, vehicle_hosts=vehicle_hosts,
        zenoh_port=free_port(), port=free_port(), deployment=f"exp-{spec.name}-{seed}",
        policy=spec.policy, learning=spec.learning, out_dir=str(run_dir), log_dir=str(run_dir / "logs"),
        method=spec.name, twin=True, backup_every_s=backup_every_s,
        temperature=sc.agent.temperature_min if spec.offline == "paired" else None,
        preset_agents=str(online_checkpoint(ckpt, source_seed(seed))) if spec.offline else None,
        preset_as_reference=spec.offline == "reference",
        save_agents=str(online_checkpoint(ckpt, seed)) if spec.is_online else None,
    )  # fmt: skip
    wall = time.perf_counter()
    with Stack(cfg) as stack:
        if late_host_at_s is not None:
            stack.add_host("host-late", join_at_s=late_host_at_s)
        # the orchestrator writes run.json last, at the end
        stack.wait_for(run_dir / "run.json", timeout_s=timeout_s,
                       each_step=None if progress is None else _clock_reporter(stack, progress))
        tasks = stack.rest("/api/v1/tasks")  # in task_id order
        events = [TwinEvent.model_validate(e).record() for e in stack.rest("/api/v1/events")]  # run.json's form
        jobs = [JobView.model_validate(j) for j in stack.rest("/api/v1/twin/jobs")]
    wall = time.perf_counter() - wall
    return MethodResult(spec.name, seed, [task_record(t) for t in tasks], events, wall, synced_twin_jobs(jobs))


def run(req: RunRequest) -> MethodResult:
    return run_on_services(req.scenario, req.sc, req.spec, req.seed, req.time_scale, req.checkpoint_dir,
                           req.work_dir, progress=req.progress)


SERVICES = RunEngine(run, parallel=False)  # each stack is 21+ processes: it uses every core by itself
