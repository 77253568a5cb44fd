"""The twin's what-if queries over the services (`twinloop.whatif.what_if`, the core's answer), one at a time.

Each runs in a child process of its own: libsumo holds one simulation per process and the twin's training holds
this one's, and a child can be stopped at once. A twin job preempts it (`DigitalTwin.snapshot` kills it before it
takes Phi), so a what-if never delays a trigger or a sync; the orchestrator starts one only while no job is open.
The child is told its inputs once (pickled over the pipe) and answers progress, then the answer or its error.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import threading
import time
from typing import Literal

from proto.messages import WhatIfAsk, WhatIfOutcome, WhatIfRun
from twinloop.lifetime import die_with_parent
from twinloop.scenario import Scenario
from twinloop.world import Snapshot

log = logging.getLogger("twinloop.twin")
KILL_WAIT_S = 10.0  # a terminated child is killed after this long
PROGRESS_EVERY_S = 1.0  # the child reports its progress at most this often (wall time)


def _child(conn, sc: Scenario, snap: Snapshot, ask: WhatIfAsk, seed: int, policy: str) -> None:
    import torch

    from twinloop.whatif import what_if

    die_with_parent()  # a twin that is gone takes its question with it
    torch.set_num_threads(1)
    last = 0.0

    def progress(t: float) -> None:
        nonlocal last
        if time.monotonic() - last >= PROGRESS_EVERY_S:
            last = time.monotonic()
            conn.send(("progress", t))

    try:
        answer = what_if(sc, snap, ask.change, seed, policy, ask.learning, progress)
    except Exception as exc:  # the reason goes to the record; the child ends either way
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("answer", answer.record()))


class WhatIfRunner:
    """The twin's one what-if at a time: `start` it from a Phi, read `record`, `cancel` (or preempt) it."""

    def __init__(self, sc: Scenario, seed: int, policy: str):
        self.sc, self.seed, self.policy = sc, seed, policy
        self.record: WhatIfRun | None = None  # the last what-if, with its outcomes once answered
        self._proc: mp.process.BaseProcess | None = None
        self._follower: threading.Thread | None = None  # the one thread that reads and reaps the child
        self._lock = threading.Lock()

    @property
    def running(self) -> bool:
        return self.record is not None and self.record.state == "running"

    def start(self, ask: WhatIfAsk, snap: Snapshot) -> WhatIfRun:
        """Answer `ask` from `snap` in a child process; the caller has checked that none runs."""
        ctx = mp.get_context("spawn")
        conn, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_child, args=(child, self.sc, snap, ask, self.seed, self.policy), daemon=True,
                           name=f"twinloop-whatif-{ask.whatif_id}")
        with self._lock:
            self.record = WhatIfRun(whatif_id=ask.whatif_id, state="running", snapshot=ask.snapshot,
                                    snapshot_t=snap.time_s, work_s=ask.change.work_s(self.sc.twin.t_dt_s))
            self._proc = proc
        proc.start()
        child.close()
        self._follower = threading.Thread(target=self._follow, args=(ask.whatif_id, proc, conn, time.monotonic()),
                                          name="twin-whatif", daemon=True)
        self._follower.start()
        log.info("what-if %s: asked at t=%g s (%s snapshot)", ask.whatif_id, snap.time_s, ask.snapshot)
        return self.record

    def _follow(self, whatif_id: str, proc: mp.process.BaseProcess, conn, started: float) -> None:
        """Take the child's reports until its answer, its error, or its end."""
        try:
            while True:
                try:
                    kind, value = conn.recv()
                except (EOFError, OSError):
                    proc.join(KILL_WAIT_S)
                    self._end(whatif_id, "failed", error=f"its process ended without an answer (exit code "
                                                         f"{proc.exitcode})", wall_s=time.monotonic() - started)
                    return
                if kind == "progress":
                    self._update(whatif_id, progress_sim_s=value)
                elif kind == "answer":
                    outcomes = {k: WhatIfOutcome(**value[k]) if value[k] is not None else None
                                for k in ("current", "retrained")}
                    self._end(whatif_id, "answered", wall_s=time.monotonic() - started,
                              progress_sim_s=self.record.work_s, **outcomes)
                    return
                else:
                    self._end(whatif_id, "failed", error=value, wall_s=time.monotonic() - started)
                    return
        finally:
            conn.close()
            proc.join(KILL_WAIT_S)

    def _update(self, whatif_id: str, **changes) -> None:
        with self._lock:
            if self.record is not None and self.record.whatif_id == whatif_id and self.record.state == "running":
                self.record = self.record.model_copy(update=changes)

    def _end(self, whatif_id: str, state: str, **changes) -> None:
        self._update(whatif_id, state=state, **changes)
        if self.record.whatif_id == whatif_id:
            log.info("what-if %s: %s%s", whatif_id, self.record.state,
                     f" ({self.record.error})" if self.record.error else "")

    def cancel(self, why: str, state: Literal["failed", "preempted"] = "failed") -> WhatIfRun | None:
        """Stop the running what-if at once (its record ends in `state`, with `why`); the last record, whatever it
        is. Its follower reaps the child (one thread only: two that wait for one process race for its exit
        status)."""
        with self._lock:
            proc, follower, record = self._proc, self._follower, self.record
            if record is not None and record.state == "running":
                self.record = record.model_copy(update={"state": state, "error": why})
        if proc is None or follower is None or not follower.is_alive():
            return self.record
        proc.terminate()
        follower.join(KILL_WAIT_S)
        if follower.is_alive():  # the child ignored SIGTERM
            proc.kill()
            follower.join(KILL_WAIT_S)
        return self.record

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.cancel("the twin stopped")
