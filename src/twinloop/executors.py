"""Where `twinloop experiment` executes its runs: `local` (a process pool on this machine, the default) or `ray`
(each run a task on a Ray cluster: `pip install twinloop[ray]`).

Both take the same list of runs, each (method, seed) with its request and, for an Offline run, the Online run
whose checkpoint it deploys; both report progress to one queue (the progress bars) and return every result and
every failure. A run is seeded and self-contained, so where it executes changes none of its records.

`local` starts an Offline run once its Online run has finished. `ray` submits the whole grid at once and
expresses the dependency to Ray: the Online task's result (its records and its checkpoint's bytes) is an
argument of the Offline task, so Ray starts it when that result exists, on whichever node, without a shared
file system; a failed task is retried once (`max_retries`, `retry_exceptions`).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import socket
import traceback
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from twinloop.errors import InputError
from twinloop.lifetime import die_with_parent
from twinloop.plugins import RunEngine, RunRequest

if TYPE_CHECKING:
    from twinloop.inprocess import MethodResult  # it imports torch: not at the command line's start

EXECUTORS = ("local", "ray")
RAY_RETRIES = 1  # a Ray task that fails (its node lost, or the run raised) is run once more, then reported
RAY_CONNECT_S = 10.0  # the head's port must answer within this
SERIAL_RUN_CPUS = 2  # what a Ray task of an engine that is not parallel (a whole stack per run) reserves


class ExecutorError(InputError):
    """The executor asked for cannot start (unknown, Ray missing, its cluster unreachable): nothing has run."""


RunKey = tuple[str, int]  # (method, seed)


@dataclass(frozen=True)
class Run:
    request: RunRequest
    after: RunKey | None = None  # the Online run whose checkpoint this (Offline) run deploys
    keep_checkpoint: bool = False  # an Offline run deploys this (Online) run's checkpoint

    @property
    def key(self) -> RunKey:
        return self.request.spec.name, self.request.seed


@dataclass(frozen=True)
class RunFailure:
    """Why a run did not finish: its error in a line, and the traceback where it raised (run.json keeps both)."""

    error: str
    traceback: str = ""

    @classmethod
    def of(cls, exc: BaseException) -> RunFailure:
        # a worker's exception carries the worker's own traceback as its cause (concurrent.futures)
        return cls(f"{type(exc).__name__}: {exc}", "".join(traceback.format_exception(exc)))


@dataclass
class Outcome:
    results: dict[RunKey, MethodResult] = field(default_factory=dict)
    failures: dict[RunKey, RunFailure] = field(default_factory=dict)  # each run that did not finish


def run_one(engine: RunEngine, req: RunRequest, queue) -> MethodResult:
    """One run on this process, its progress (simulated seconds) put on `queue` as (method/seed, t)."""
    key = f"{req.spec.name}/s{req.seed}"

    def progress(t: float) -> None:
        queue.put((key, t))

    progress(0.0)  # the bar shows from the start, also for an engine that reports no progress itself
    result = engine.run(dataclasses.replace(req, progress=progress))
    progress(req.sc.duration_s)
    return result


def run_local(engine: RunEngine, runs: list[Run], queue, jobs: int) -> Outcome:
    """A spawn process pool of `jobs` workers (one for an engine that is not parallel; each dies with this process);
    an Offline run is submitted once its Online run has finished, and fails without running if that run failed."""
    outcome, waiting = Outcome(), [r for r in runs if r.after is not None]
    with ProcessPoolExecutor(max_workers=jobs if engine.parallel else 1, mp_context=mp.get_context("spawn"),
                             initializer=die_with_parent) as pool:
        running: dict[Future, Run] = {pool.submit(run_one, engine, r.request, queue): r for r in runs
                                      if r.after is None}
        while running:
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                run = running.pop(fut)
                try:
                    outcome.results[run.key] = fut.result()
                except Exception as exc:
                    outcome.failures[run.key] = RunFailure.of(exc)
                for dependent in [w for w in waiting if w.after == run.key]:
                    waiting.remove(dependent)
                    if run.key in outcome.failures:
                        outcome.failures[dependent.key] = RunFailure(f"its source run {run.key} failed")
                    else:
                        running[pool.submit(run_one, engine, dependent.request, queue)] = dependent
    return outcome


def _on_ray(engine: RunEngine, run: Run, queue, source: tuple[MethodResult, bytes | None] | None
            ) -> tuple[MethodResult, bytes | None]:
    """A Ray task: the source run's checkpoint written where this run reads it, then the run; returns its result
    and, where an Offline run deploys it, its own checkpoint's bytes."""
    import torch

    from twinloop.offline import online_checkpoint

    torch.set_num_threads(1)  # as the local workers: one thread per run
    if source is not None and source[1] is not None:
        write_atomically(online_checkpoint(run.request.checkpoint_dir, run.after[1]), source[1])
    result = run_one(engine, run.request, queue)
    checkpoint = online_checkpoint(run.request.checkpoint_dir, run.request.seed)
    return result, checkpoint.read_bytes() if run.keep_checkpoint else None


def write_atomically(path: Path, data: bytes) -> None:
    """`data` at `path` whole or not at all: a reader (an Offline run on this node) never sees half a checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def ray_queue():
    """A queue that Ray tasks on any node can put progress on (a Ray actor)."""
    from ray.util.queue import Queue

    return Queue()


def connect_ray(address: str | None) -> None:
    """Join the Ray cluster at `address` (host:port of its head; None: start one on this machine). A head that
    does not answer within RAY_CONNECT_S is an error at once (Ray itself would retry for minutes)."""
    try:
        import ray
    except ImportError:
        raise ExecutorError("--executor ray needs Ray: pip install 'twinloop[ray]'") from None
    if address is not None and ":" in address:
        host, _, port = address.rpartition(":")
        try:
            socket.create_connection((host, int(port)), timeout=RAY_CONNECT_S).close()
        except (OSError, ValueError) as exc:
            raise ExecutorError(f"cannot reach the Ray cluster at {address}: {exc}") from None
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ExecutorError(f"cannot reach the Ray cluster at {address}: {exc}") from None


def disconnect_ray() -> None:
    import ray

    ray.shutdown()  # a cluster this process started goes with it; a running one stays


def run_ray(engine: RunEngine, runs: list[Run], queue, on_checkpoint: Callable[[Run, bytes], None]) -> Outcome:
    """Every run a Ray task, submitted at once, Offline ones depending on their Online task's result; results
    collected as they finish. `on_checkpoint` keeps each Online checkpoint an Offline run deploys (the outputs'
    checkpoints/, as a local run leaves them)."""
    import ray

    task = ray.remote(_on_ray).options(num_cpus=1 if engine.parallel else SERIAL_RUN_CPUS, max_retries=RAY_RETRIES,
                                       retry_exceptions=True)
    refs: dict[RunKey, ray.ObjectRef] = {}
    by_ref: dict[ray.ObjectRef, Run] = {}
    for run in sorted(runs, key=lambda r: r.after is not None):  # every source before the runs that need it
        ref = task.remote(engine, run, queue, None if run.after is None else refs[run.after])
        refs[run.key], by_ref[ref] = ref, run
    outcome = Outcome()
    pending = list(by_ref)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        run = by_ref[ready[0]]
        try:
            result, checkpoint = ray.get(ready[0])
        except ray.exceptions.RayError as exc:
            outcome.failures[run.key] = RunFailure(_ray_error(exc), str(exc))
            continue
        outcome.results[run.key] = result
        if checkpoint is not None:
            on_checkpoint(run, checkpoint)
    return outcome


def _ray_error(exc: Exception) -> str:
    """The run's own error where it raised (not Ray's whole traceback), else what Ray says."""
    cause = getattr(exc, "cause", None)
    return f"{type(cause).__name__}: {cause}" if cause is not None else str(exc).strip().splitlines()[0]
