"""rsu_server: one process per RSU.

`--all` runs every RSU of the scenario, each as its own process (the compose service `rsu_server`).

Keys in: rsu/<j>/status (drain to a tick, answer f_j and L_j), rsu/<j>/offload (accept a tick's tasks in
order, answer each task's computation time), rsu/<j>/event (a rate change from a tick on).
The queue is the core's ServerQueue, the same one the in-process engine runs.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
from dataclasses import dataclass

from proto import decode, encode
from proto.messages import (
    Ack,
    OffloadReply,
    OffloadRequest,
    OffloadResult,
    RsuEvent,
    RsuStatus,
    RsuStatusRequest,
)
from services.common import (
    DEFAULT_ENDPOINT,
    Service,
    add_common_args,
    fetch_run_info,
    query_payload,
    setup_logging,
)
from twinloop.scenario import Scenario
from twinloop.servers import Offload, ServerQueue

log = logging.getLogger("twinloop.rsu")


@dataclass(frozen=True)
class RsuSettings:
    """An RSU process's (or the supervisor's) settings, from its flags."""

    server: int | None  # None: the supervisor of every RSU (--all)
    connect: str = DEFAULT_ENDPOINT
    deployment: str = "default"
    log_level: str = "INFO"
    watch_s: float = 0.5  # the supervisor looks at its children this often
    child_stop_s: float = 10.0  # a child still running this long after SIGTERM is killed

    @classmethod
    def parse(cls, argv: list[str] | None = None) -> RsuSettings:
        p = argparse.ArgumentParser(prog="rsu_server", description=__doc__)
        which = p.add_mutually_exclusive_group(required=True)
        which.add_argument("--server", type=int, help="RSU index 0..N-1")
        which.add_argument("--all", action="store_true", help="one process per RSU of the run's scenario")
        add_common_args(p)
        a = p.parse_args(argv)
        return cls(server=None if a.all else a.server, connect=a.connect, deployment=a.deployment,
                   log_level=a.log_level)


def run_all(args: RsuSettings) -> int:
    """Every RSU of the scenario from one command (one container): each RSU is still its own process with
    its own session; this supervisor forwards SIGTERM, and exits (non-zero) if any RSU dies."""
    svc = Service("rsu-supervisor", args.connect, args.deployment)
    svc.install_signal_handlers()
    n = Scenario.model_validate(fetch_run_info(svc, timeout=float("inf")).scenario).n_servers
    env = {k: v for k, v in os.environ.items() if k != "TWINLOOP_READY_FILE"}  # the supervisor reports readiness
    base = [sys.executable, "-m", "services.rsu_server", "--connect", args.connect, "--deployment", args.deployment,
            "--log-level", args.log_level]
    children = [subprocess.Popen([*base, "--server", str(j)], env=env) for j in range(n)]
    rc = 0
    try:
        svc.wait_alive(svc.keys.alive_all("rsu"), n)
        svc.ready()
        log.info("all %d RSU processes serving", n)
        while not svc.stop.wait(args.watch_s):
            dead = [j for j, c in enumerate(children) if c.poll() is not None]
            if dead:
                log.error("RSU process(es) %s exited; stopping the others", dead)
                rc = 1
                break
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


def main(argv: list[str] | None = None) -> int:
    args = RsuSettings.parse(argv)
    if args.server is None:
        setup_logging(args.log_level, "rsu-supervisor")
        return run_all(args)
    setup_logging(args.log_level, f"rsu{args.server}")

    svc = Service(f"rsu{args.server}", args.connect, args.deployment)
    svc.install_signal_handlers()
    info = fetch_run_info(svc)
    sc = Scenario.model_validate(info.scenario)
    if not 0 <= args.server < sc.n_servers:
        raise SystemExit(f"--server {args.server}: the scenario has servers 0..{sc.n_servers - 1}")
    rsu = ServerQueue(args.server, sc.servers[args.server].rate_hz, sc.step_s, sc.last_tick)
    keys = svc.keys

    def status(q) -> bytes:
        req = decode(query_payload(q), RsuStatusRequest)
        rsu.drain_to(req.tick)
        return encode(RsuStatus(server=rsu.server, tick=rsu.tick, rate_hz=float(rsu.rate), load_cycles=float(rsu.load)))

    def offload(q) -> bytes:
        req = decode(query_payload(q), OffloadRequest)
        reply = rsu.offload(req.tick, [Offload(t.vid, t.task_id, t.demand_cycles) for t in req.tasks])
        results = [OffloadResult(task_id=task, compute_s=c) for task, c in reply.compute_s.items()]
        return encode(OffloadReply(server=rsu.server, tick=rsu.tick, results=results, load_cycles=reply.load_cycles))

    def event(q) -> bytes:
        ev = decode(query_payload(q), RsuEvent)
        rsu.schedule(ev.tick, ev.rate_hz)
        log.info("rate %.3g Hz from tick %d (%s)", ev.rate_hz, ev.tick, ev.reason)
        return encode(Ack(ok=True))

    # microsecond handlers that never block: answered on Zenoh's callback thread, saving a thread hand-off
    # per query on the hot path (Zenoh delivers one query at a time per queryable)
    svc.serve(keys.rsu_status(args.server), status, inline=True)
    svc.serve(keys.rsu_offload(args.server), offload, inline=True)
    svc.serve(keys.rsu_event(args.server), event, inline=True)
    svc.token(keys.alive("rsu", str(args.server)))
    svc.ready()
    log.info("serving %s at %.3g Hz", keys.rsu(args.server), float(rsu.rate))
    svc.stop.wait()
    svc.close()
    return 0
