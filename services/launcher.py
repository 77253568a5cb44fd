"""`twinloop up`: the whole stack as local processes around an embedded Zenoh router.

Every RSU, vehicle host, the PT, the twin and the orchestrator is its own process (`python -m services.X`).
Stopping (Ctrl-C, SIGTERM, or `Stack.stop()`) sends SIGTERM to every child, waits, then kills what is left:
no process is left behind.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.common import open_router

log = logging.getLogger("twinloop.launcher")


@dataclass
class StackConfig:
    scenario: str = "reference"
    time_scale: float = 1.0
    seed: int = 1
    clock: str = "lockstep"
    speed: float = 1.0
    vehicle_hosts: int = 2
    host_capacity: int = 0
    zenoh_port: int = 7447
    port: int = 8080
    deployment: str = "default"
    policy: str = "d3qn"
    learning: bool = True
    temperature: float | None = None
    preset_agents: str | None = None
    save_agents: str | None = None
    timings: str | None = None
    backup_every_s: float = 0.0  # periodic agent backups (a killed host's vehicles restart from them)
    orchestrator_mode: str = "scheduled"  # scheduled | detect | manual
    k: int | None = None  # scheduled triggers per phase (None: manual triggers only)
    t_dt_s: float | None = None
    multi: bool = False
    exploit: bool = False
    out_dir: str | None = None
    twin: bool = True
    orchestrator: bool = True
    start_held: bool = True
    log_dir: str | None = None
    extra_env: dict = field(default_factory=dict)


def hosts_needed(peak_vehicles: int, vehicle_hosts: int, capacity: int) -> int:
    """Hosts to start: `vehicle_hosts`, or with a capacity enough for the largest fleet plus one spare (the
    PT waits for a host with room, so a fleet that does not fit would stall the run)."""
    if capacity <= 0:
        return vehicle_hosts
    return max(vehicle_hosts, math.ceil(peak_vehicles / capacity) + 1)


class Stack:
    def __init__(self, cfg: StackConfig):
        self.cfg = cfg
        self.endpoint = f"tcp/127.0.0.1:{cfg.zenoh_port}"
        self.procs: dict[str, subprocess.Popen] = {}
        self.n_hosts = cfg.vehicle_hosts  # vehicle hosts started (more with a host capacity)
        self.router = None
        self.zenohd: subprocess.Popen | None = None
        self._logs: list = []

    # ---- processes ------------------------------------------------------------------------------
    def _spawn(self, name: str, module: str, *args: str) -> subprocess.Popen:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **self.cfg.extra_env}
        cmd = [sys.executable, "-m", module, "--connect", self.endpoint, "--deployment", self.cfg.deployment, *args]
        out = subprocess.DEVNULL
        if self.cfg.log_dir:
            Path(self.cfg.log_dir).mkdir(parents=True, exist_ok=True)
            out = open(Path(self.cfg.log_dir) / f"{name}.log", "w")  # noqa: SIM115 (closed in stop)
            self._logs.append(out)
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs[name] = proc
        return proc

    def start_router(self) -> None:
        binary = shutil.which("zenohd")
        if binary and os.environ.get("TWINLOOP_ROUTER", "auto") != "python":
            self.zenohd = subprocess.Popen([binary, "-l", self.endpoint, "--no-multicast-scouting",
                                            "--rest-http-port", "none"], stdout=subprocess.DEVNULL,
                                           stderr=subprocess.DEVNULL, start_new_session=True)
        else:
            self.router = open_router(self.endpoint)  # embedded: a Python session in router mode

    def add_host(self, name: str | None = None, join_at_s: float | None = None) -> str:
        """Start one more vehicle host; with join_at_s it offers itself only once the clock passes that time."""
        name = name or f"host{len([n for n in self.procs if n.startswith('host')])}"
        args = ["--host-id", name]
        if join_at_s is not None:
            args += ["--join-at", str(join_at_s)]
        if self.cfg.host_capacity:
            args += ["--capacity", str(self.cfg.host_capacity)]
        self._spawn(name, "services.vehicle_agent", *args)
        return name

    def kill(self, name: str) -> None:
        """SIGKILL one process (a crash: no goodbye, no hand-back)."""
        _signal_group(self.procs[name], signal.SIGKILL)
        self.procs[name].wait(timeout=10)

    def start(self) -> None:
        c = self.cfg
        self.start_router()
        from twinloop.scenario import load_scenario

        sc = load_scenario(c.scenario)
        n_servers = sc.n_servers
        self.n_hosts = hosts_needed(max(p.vehicles for p in sc.phases), c.vehicle_hosts, c.host_capacity)
        pt_args = ["--scenario", c.scenario, "--time-scale", str(c.time_scale), "--seed", str(c.seed),
                   "--clock", c.clock, "--speed", str(c.speed), "--policy", c.policy, "--linger",
                   "--min-hosts", str(max(1, c.vehicle_hosts))]  # the run starts once the hosts asked for are up
        if not c.learning:
            pt_args.append("--no-learning")
        if c.temperature is not None:
            pt_args += ["--temperature", str(c.temperature)]
        if c.preset_agents:
            pt_args += ["--preset-agents", c.preset_agents]
        if c.save_agents:
            pt_args += ["--save-agents", c.save_agents]
        if c.timings:
            pt_args += ["--timings", c.timings]
        if c.backup_every_s:
            pt_args += ["--backup-every", str(c.backup_every_s)]
        if c.start_held:  # the orchestrator arms its holds, then resumes
            pt_args.append("--start-held")
        self._spawn("pt", "services.pt_simulator", *pt_args)
        for j in range(n_servers):
            self._spawn(f"rsu{j}", "services.rsu_server", "--server", str(j))
        for _ in range(self.n_hosts):
            self.add_host()
        if c.twin:
            self._spawn("twin", "services.digital_twin")
        if c.orchestrator:
            o_args = ["--port", str(c.port), "--mode", c.orchestrator_mode]
            if c.k is not None:
                o_args += ["--k", str(c.k)]
            if c.t_dt_s is not None:
                o_args += ["--t-dt", str(c.t_dt_s)]
            if c.multi:
                o_args.append("--multi")
            if c.exploit:
                o_args.append("--exploit")
            if c.out_dir:
                o_args += ["--out", c.out_dir]
            self._spawn("orchestrator", "services.orchestrator", *o_args)

    def alive(self) -> dict[str, bool]:
        return {n: p.poll() is None for n, p in self.procs.items()}

    def stop(self, timeout: float = 15.0) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                _signal_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(proc, signal.SIGKILL)
                proc.wait(timeout=5)
        if self.zenohd is not None:
            self.zenohd.terminate()
            self.zenohd.wait(timeout=10)
        if self.router is not None:
            self.router.close()
            self.router = None
        for f in self._logs:
            f.close()

    def __enter__(self) -> Stack:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)  # the child and anything it started (the twin's workers)
