"""rsu_server: one process per RSU.

`--all` runs every RSU of the scenario, each as its own process (the compose service `rsu_server`).

Keys in: rsu/<j>/restore (take up the PT's mirror of the queue), rsu/<j>/status (f_j and L_j at a tick, read
without draining: reads never write), rsu/<j>/offload (accept a tick's tasks in order, answer each task's
computation time), rsu/<j>/event (a rate change from a tick on). The queue is the core's ServerQueue, the same one the in-process engine runs.

An RSU process answers nothing but restore until the PT has restored it, so a restarted process (killed, or its
container restarted) can never answer from an empty queue: the PT gives it the exact backlog its mirror holds
and retries what the old copy did not answer. Requests carry the epoch of the restore they are meant for; one
meant for an older copy is refused (`RsuServer`). The supervisor (`--all`) restarts an RSU process that dies.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import ClassVar, Self

from pydantic import Field, PositiveFloat, model_validator

from proto import decode, encode
from proto.acl import RSU_IDENTITIES, rsu_identity
from proto.messages import (
    Ack,
    OffloadReply,
    OffloadRequest,
    OffloadResult,
    RsuEvent,
    RsuRestore,
    RsuStatus,
    RsuStatusRequest,
)
from services.common import Service, fetch_run_info, query_payload, setup_logging
from services.settings import ServiceSettings
from twinloop.scenario import Scenario
from twinloop.servers import Offload, ServerInputError, ServerQueue

log = logging.getLogger("twinloop.rsu")


class RsuSettings(ServiceSettings):
    """An RSU process's (or the supervisor's) settings (services.settings: each a flag and a TWINLOOP_ variable)."""

    prog: ClassVar[str] = "rsu_server"

    server: int | None = Field(None, ge=0)
    """this process's RSU, 0..N-1"""
    all: bool = False
    """the supervisor: one process per RSU of the run's scenario"""
    watch_s: PositiveFloat = 0.5
    """the supervisor looks at its children this often"""
    child_stop_s: PositiveFloat = 10.0
    """a child still running this long after SIGTERM is killed"""
    max_restarts: int = Field(10, ge=0)
    """per RSU: one that keeps dying past this ends the supervisor (non-zero)"""

    @model_validator(mode="after")
    def _one_role(self) -> Self:
        if (self.server is None) == (not self.all):
            raise ValueError("give exactly one of --server J and --all")
        return self


def child_environments(n: int) -> list[dict[str, str]]:
    """Each RSU process's environment: the supervisor's, with RSU j's own Zenoh identity (`rsu<j>`, its password
    from $TWINLOOP_ZENOH_RSU_PASSWORDS_FILE, lines `rsu<j>:<password>`) where the bus is secured (the supervisor
    has a user), so that one RSU's credentials answer only under its own name (proto.acl.ONE_RSU)."""
    env = {k: v for k, v in os.environ.items() if k != "TWINLOOP_READY_FILE"}  # the supervisor reports readiness
    if not env.get("TWINLOOP_ZENOH_USER"):
        return [env] * n
    path = env.pop("TWINLOOP_ZENOH_RSU_PASSWORDS_FILE", "")
    if not path:
        raise SystemExit("rsu_server --all on a secured bus needs TWINLOOP_ZENOH_RSU_PASSWORDS_FILE (each RSU's "
                         "own credentials: `make secrets` writes secrets/zenoh/rsu-passwords)")
    passwords = dict(line.split(":", 1) for line in Path(path).read_text().split() if ":" in line)
    if missing := [rsu_identity(j) for j in range(n) if rsu_identity(j) not in passwords]:
        raise SystemExit(f"the scenario has {n} RSUs; {path} has no credentials for {', '.join(missing[:3])}"
                         f"{' ...' if len(missing) > 3 else ''} (at most {RSU_IDENTITIES} RSUs on a secured bus)")
    env.pop("TWINLOOP_ZENOH_PASSWORD_FILE", None)
    return [{**env, "TWINLOOP_ZENOH_USER": rsu_identity(j), "TWINLOOP_ZENOH_PASSWORD": passwords[rsu_identity(j)]}
            for j in range(n)]


def run_all(args: RsuSettings) -> int:
    """Every RSU of the scenario from one command (one container): each RSU is still its own process with its
    own session and its own identity. An RSU process that dies is started again (the PT restores its queue); one
    that died more than `max_restarts` times, or a SIGTERM, stops them all."""
    svc = Service.of("rsu-supervisor", args)
    svc.install_signal_handlers()
    n = Scenario.model_validate(fetch_run_info(svc, timeout=float("inf")).scenario).n_servers
    envs = child_environments(n)
    base = [sys.executable, "-m", "services.rsu_server", "--zenoh", args.zenoh, "--deployment", args.deployment,
            "--log", args.log, "--log-format", args.log_format]
    start = lambda j: subprocess.Popen([*base, "--server", str(j)], env=envs[j])  # noqa: E731
    children = [start(j) for j in range(n)]
    restarts = [0] * n
    rc = 0
    try:
        svc.wait_alive(svc.keys.alive_all("rsu"), n)
        svc.ready()
        log.info("all %d RSU processes serving", n)
        while rc == 0 and not svc.stop.wait(args.watch_s):
            for j, child in enumerate(children):
                if child.poll() is None or svc.stop.is_set():
                    continue
                if restarts[j] >= args.max_restarts:
                    log.error("RSU %d exited (code %s) after %d restarts: stopping the others", j, child.returncode,
                              restarts[j])
                    rc = 1
                    break
                restarts[j] += 1
                log.warning("RSU %d exited (code %s): starting it again (restart %d of at most %d)", j,
                            child.returncode, restarts[j], args.max_restarts)
                children[j] = start(j)
    finally:
        for c in children:
            if c.poll() is None:
                c.send_signal(signal.SIGTERM)
        for c in children:
            try:
                c.wait(timeout=args.child_stop_s)
            except subprocess.TimeoutExpired:
                c.kill()
        svc.close()
    return rc


class RsuServer:
    """One RSU's answers: its queue, and the epoch of the PT's last restore (0: not restored yet)."""

    def __init__(self, queue: ServerQueue):
        self.queue = queue
        self.epoch = 0
        self.run_id: str | None = None
        self.incarnation = 0

    def restore(self, msg: RsuRestore) -> Ack:
        """Take up the PT's queue. A restore of another run (a new PT), or of a later incarnation of this run (its
        PT resumed from a checkpoint), resets the epochs: the earlier one is over."""
        if msg.run_id == self.run_id and msg.incarnation < self.incarnation:
            raise ServerInputError(f"restore of incarnation {msg.incarnation}: already at {self.incarnation}")
        if (msg.run_id, msg.incarnation) != (self.run_id, self.incarnation):
            self.epoch = 0
        elif msg.epoch <= self.epoch:
            raise ServerInputError(f"restore of epoch {msg.epoch}: already at epoch {self.epoch}")
        self.queue.restore(msg.tick, msg.rate_hz, msg.load_cycles)
        self.epoch, self.run_id, self.incarnation = msg.epoch, msg.run_id, msg.incarnation
        return Ack(ok=True)

    def _check(self, epoch: int | None) -> None:
        if self.epoch == 0:
            raise ServerInputError("not restored yet: the PT has not given this RSU process its queue")
        if epoch is not None and epoch != self.epoch:
            raise ServerInputError(f"epoch {epoch}: this RSU process holds epoch {self.epoch}")

    def status(self, req: RsuStatusRequest) -> RsuStatus:
        """(f_j, L_j) at the asked tick, read without draining: a status read cannot move the queue past the
        PT's clock (only the PT's offloads and events advance it)."""
        self._check(None)
        rate, load = self.queue.state_at(req.tick)
        return RsuStatus(server=self.queue.server, tick=req.tick, rate_hz=float(rate), load_cycles=float(load))

    def offload(self, req: OffloadRequest) -> OffloadReply:
        self._check(req.epoch)
        q = self.queue
        reply = q.offload(req.tick, [Offload(t.vid, t.task_id, t.demand_cycles) for t in req.tasks])
        results = [OffloadResult(task_id=task, compute_s=c) for task, c in reply.compute_s.items()]
        return OffloadReply(server=q.server, tick=q.tick, results=results, load_cycles=reply.load_cycles)

    def event(self, ev: RsuEvent) -> Ack:
        self._check(ev.epoch)
        self.queue.schedule(ev.tick, ev.rate_hz)
        log.info("rate %.3g Hz from tick %d (%s)", ev.rate_hz, ev.tick, ev.reason)
        return Ack(ok=True)


def main(argv: list[str] | None = None) -> int:
    args = RsuSettings.parse(argv)
    if args.all:
        setup_logging(args.log, "rsu-supervisor", args.log_format)
        return run_all(args)
    setup_logging(args.log, f"rsu{args.server}", args.log_format)

    svc = Service.of(f"rsu{args.server}", args)
    svc.install_signal_handlers()
    info = fetch_run_info(svc)
    sc = Scenario.model_validate(info.scenario)
    if not 0 <= args.server < sc.n_servers:
        raise SystemExit(f"--server {args.server}: the scenario has servers 0..{sc.n_servers - 1}")
    rsu = RsuServer(ServerQueue(args.server, sc.servers[args.server].rate_hz, sc.step_s, sc.last_tick))
    keys = svc.keys
    handlers = {keys.rsu_restore(args.server): (RsuRestore, rsu.restore),
                keys.rsu_status(args.server): (RsuStatusRequest, rsu.status),
                keys.rsu_offload(args.server): (OffloadRequest, rsu.offload),
                keys.rsu_event(args.server): (RsuEvent, rsu.event)}
    for key, (request_type, answer) in handlers.items():
        # microsecond handlers that never block: answered on Zenoh's callback thread, saving a thread hand-off
        # per query on the hot path (Zenoh delivers one query at a time per queryable)
        svc.serve(key, lambda q, t=request_type, f=answer: encode(f(decode(query_payload(q), t))), inline=True)
    svc.claim("rsu", str(args.server))
    svc.token(keys.alive("rsu", str(args.server)))
    svc.ready()
    log.info("serving %s (answering once the PT restores it)", keys.rsu(args.server))
    svc.stop.wait()
    svc.close()
    return 0
