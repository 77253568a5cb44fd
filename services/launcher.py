"""`twinloop up`: the whole stack as local processes around an embedded Zenoh router.

Every RSU, vehicle host, the PT, the twin and the orchestrator is its own process (`python -m services.X`).
Stopping (Ctrl-C, SIGTERM, or `Stack.stop()`) sends SIGTERM to every child, waits, then kills what is left:
no process is left behind. The bus is secured by default: the stack draws Zenoh credentials for each role
(proto.acl.ROLES, and each RSU its own) for this run only, kept in a private temporary folder removed at stop, and its router enforces
the access rules (`insecure=True`, `twinloop up --insecure`, turns both off for debugging). The `up` subcommand is registered under the `twinloop.commands` entry-point group
(pyproject.toml): the core's CLI finds it there and never imports this package.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from proto.acl import IDENTITIES, ROLES, router_access_control
from services.common import Credentials, RouterSecurity, open_router, router_config
from twinloop.curves import TENSORBOARD_DIR
from twinloop.methods import MethodSpec, parse_method
from twinloop.policies import DEFAULT_POLICY, PolicyError
from twinloop.scenario import ScenarioError

if TYPE_CHECKING:
    from collections.abc import Callable

log = logging.getLogger("twinloop.launcher")


def free_port() -> int:
    """A TCP port free on loopback right now (the OS picks it), for a stack's REST or Zenoh endpoint."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    policy: str = DEFAULT_POLICY
    learning: bool = True
    temperature: float | None = None
    preset_agents: str | None = None
    preset_as_reference: bool = False  # the reference's Offline: clones for missing ids, tau_start (twinloop.offline)
    save_agents: str | None = None
    timings: str | None = None
    backup_every_s: float = 0.0  # periodic agent backups (a killed host's vehicles restart from them)
    checkpoint_dir: str | None = None  # the PT's checkpoint (a killed PT started again resumes from it)
    checkpoint_every_s: float = 0.0  # simulated seconds between the PT's checkpoints (and after every hold)
    rsu_restart_s: float | None = None  # how long the PT waits for a failed RSU to be back (its default when None)
    twin_agent_window: int | None = None  # agent states the twin keeps in flight (its default when None)
    method: str = "online"  # the orchestrator's (twinloop.methods: dt-k1, dt-detect, ...; online: REST triggers only)
    orchestrator_args: tuple[str, ...] = ()  # more of its flags (a lease, a fault point)
    train_deadline_s: float | None = None  # the orchestrator's default when None
    out_dir: str | None = None
    twin: bool = True
    orchestrator: bool = True
    start_held: bool = True
    log_dir: str | None = None
    insecure: bool = False  # no Zenoh credentials, no access rules (debugging only)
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
        self._commands: dict[str, tuple[str, tuple[str, ...]]] = {}  # name -> (module, args): for restart()
        self.n_hosts = cfg.vehicle_hosts  # vehicle hosts started (more with a host capacity)
        self.router = None
        self.zenohd: subprocess.Popen | None = None
        self._logs: list = []
        self._secrets: Path | None = None  # this run's users file and router config (mode 700), removed at stop
        self._passwords: dict[str, str] = {}

    # ---- the bus's credentials ---------------------------------------------------------------------
    def credentials(self, role: str) -> Credentials | None:
        """A role's (or an RSU identity's, `rsu<j>`) Zenoh credentials for this run (for a client of the test or
        bench); None when insecure."""
        if self.cfg.insecure:
            return None
        if role not in IDENTITIES:
            raise ValueError(f"role {role!r}: one of {', '.join(ROLES)}, or rsu<j>")
        return Credentials(role, self._password(role))

    def _password(self, role: str) -> str:
        if not self._passwords:
            self._passwords = {r: secrets.token_urlsafe(24) for r in IDENTITIES}
        return self._passwords[role]

    def _security(self) -> RouterSecurity | None:
        """The router's users and access rules, written once per stack (a restarted router reads the same)."""
        if self.cfg.insecure:
            return None
        if self._secrets is None:
            self._secrets = Path(tempfile.mkdtemp(prefix="twinloop-zenoh-"))
            users, rsus = self._secrets / "users.txt", self._secrets / "rsu-passwords"
            users.write_text("".join(f"{role}:{self._password(role)}\n" for role in IDENTITIES))
            rsus.write_text("".join(f"{r}:{self._password(r)}\n" for r in IDENTITIES if r not in ROLES))
            users.chmod(0o600)
            rsus.chmod(0o600)
        return RouterSecurity(str(self._secrets / "users.txt"), router_access_control(self.cfg.deployment))

    @staticmethod
    def role_of(name: str) -> str:
        """The role of a stack process by its name (pt, rsu, twin, orchestrator; every other is a vehicle host)."""
        return name if name in ROLES else "host"

    # ---- processes ------------------------------------------------------------------------------
    def _spawn(self, name: str, module: str, *args: str) -> subprocess.Popen:
        mode = "a" if name in self._commands else "w"  # a restarted process's log goes on in the same file
        self._commands[name] = (module, args)
        env = {k: v for k, v in os.environ.items() if not k.startswith("TWINLOOP_ZENOH_")}
        env.update({"PYTHONUNBUFFERED": "1", **self.cfg.extra_env})
        if (cred := self.credentials(self.role_of(name))) is not None:  # in the environment of that process only
            env.update({"TWINLOOP_ZENOH_USER": cred.user, "TWINLOOP_ZENOH_PASSWORD": cred.password})
            if name == "rsu":  # the RSUs' supervisor hands each RSU process its own identity
                self._security()
                env["TWINLOOP_ZENOH_RSU_PASSWORDS_FILE"] = str(self._secrets / "rsu-passwords")
        cmd = [sys.executable, "-m", module, "--zenoh", self.endpoint, "--deployment", self.cfg.deployment, *args]
        out = subprocess.DEVNULL
        if self.cfg.log_dir:
            Path(self.cfg.log_dir).mkdir(parents=True, exist_ok=True)
            out = open(Path(self.cfg.log_dir) / f"{name}.log", mode)  # noqa: SIM115 (closed in stop)
            self._logs.append(out)
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs[name] = proc
        return proc

    def start_router(self) -> None:
        binary = shutil.which("zenohd")
        security = self._security()
        if binary and os.environ.get("TWINLOOP_ROUTER", "auto") != "python":
            args = ["-l", self.endpoint, "--no-multicast-scouting", "--rest-http-port", "none"]
            if security is not None:
                config = self._secrets / "router.json5"
                config.write_text(json.dumps(router_config([self.endpoint], security)))
                args = ["-c", str(config), "--rest-http-port", "none"]
            self.zenohd = subprocess.Popen([binary, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                           start_new_session=True)
        else:
            self.router = open_router(self.endpoint, security)  # embedded: a Python session in router mode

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

    def restart_router(self, down_s: float = 2.0) -> None:
        """Stop the Zenoh router, and start it again on the same endpoint `down_s` later (every session of the
        stack reconnects by itself)."""
        if self.zenohd is not None:
            self.zenohd.kill()
            self.zenohd.wait(timeout=10)
        elif self.router is not None:
            self.router.close()
        time.sleep(down_s)
        self.start_router()

    def restart(self, name: str) -> None:
        """Start a process of the stack that exited (or was killed) again, as compose's restart policy does."""
        if self.procs[name].poll() is None:
            raise RuntimeError(f"{name} is still running")
        self._spawn(name, self._commands[name][0], *self._commands[name][1])

    def start(self) -> None:
        c = self.cfg
        self.start_router()
        from twinloop.scenario import load_scenario

        sc = load_scenario(c.scenario)
        self.n_hosts = hosts_needed(sc.peak_vehicles, c.vehicle_hosts, c.host_capacity)
        pt_args = ["--scenario", c.scenario, "--time-scale", str(c.time_scale), "--seed", str(c.seed),
                   "--clock", c.clock, "--speed", str(c.speed), "--policy", c.policy, "--linger",
                   "--min-hosts", str(max(1, c.vehicle_hosts))]  # the run starts once the hosts asked for are up
        if not c.learning:
            pt_args.append("--no-learning")
        if c.temperature is not None:
            pt_args += ["--temperature", str(c.temperature)]
        if c.preset_agents:
            pt_args += ["--preset-agents", c.preset_agents]
        if c.preset_as_reference:
            pt_args.append("--preset-as-reference")
        if c.save_agents:
            pt_args += ["--save-agents", c.save_agents]
        if c.timings:
            pt_args += ["--timings", c.timings]
        if c.backup_every_s:
            pt_args += ["--backup-every-s", str(c.backup_every_s)]
        if c.rsu_restart_s is not None:
            pt_args += ["--sides.rsu-restart-s", str(c.rsu_restart_s)]
        if c.checkpoint_dir:
            pt_args += ["--checkpoint-dir", c.checkpoint_dir, "--checkpoint-every-s", str(c.checkpoint_every_s)]
        if c.start_held:  # the orchestrator arms its holds, then resumes
            pt_args.append("--start-held")
        self._spawn("pt", "services.pt_simulator", *pt_args)
        # one process per RSU under their supervisor, which starts an RSU that dies again (as under compose)
        self._spawn("rsu", "services.rsu_server", "--all")
        for _ in range(self.n_hosts):
            self.add_host()
        if c.twin:
            twin_args = [] if c.twin_agent_window is None else ["--agent-window", str(c.twin_agent_window)]
            if c.out_dir:  # next to the orchestrator's curves of the physical agents (twinloop.curves)
                twin_args += ["--curves-dir", str(Path(c.out_dir) / TENSORBOARD_DIR / f"{c.method}-seed{c.seed}")]
            self._spawn("twin", "services.digital_twin", *twin_args)
        if c.orchestrator:
            o_args = ["--port", str(c.port), "--method", c.method, *c.orchestrator_args]
            if c.train_deadline_s is not None:
                o_args += ["--train-deadline-s", str(c.train_deadline_s)]
            if c.out_dir:
                o_args += ["--out", c.out_dir]
            self._spawn("orchestrator", "services.orchestrator", *o_args)

    def alive(self) -> dict[str, bool]:
        return {n: p.poll() is None for n, p in self.procs.items()}

    def exits(self, lines: int = 20) -> str:
        """Every exited process's code and the last `lines` lines of its own log (Zenoh's lines left out): what a
        failure report needs when a process died before its time."""
        out = []
        for name, proc in self.procs.items():
            if proc.poll() is None:
                continue
            log = Path(self.cfg.log_dir or "") / f"{name}.log"
            own = [ln for ln in log.read_text(errors="replace").splitlines() if "zenoh::" not in ln] \
                if self.cfg.log_dir and log.exists() else []
            out.append(f"{name} exited {proc.returncode}:\n" + "\n".join(own[-lines:]))
        return "\n".join(out)

    def wait_for(self, *paths: Path, timeout_s: float = 7200.0, each_step: Callable[[], None] | None = None) -> None:
        """Block until every path exists; a process of the stack exiting first, or the timeout, is an error.
        each_step, if given, is called at every look (every 0.2 s)."""
        deadline = time.monotonic() + timeout_s
        while not all(p.exists() for p in paths):
            if each_step is not None:
                each_step()
            dead = [n for n, ok in self.alive().items() if not ok]
            if dead or time.monotonic() > deadline:
                missing = ", ".join(str(p) for p in paths if not p.exists())
                why = f"process(es) exited: {', '.join(dead)}" if dead else f"no {missing} after {timeout_s:g} s"
                raise RuntimeError(f"stack {self.cfg.deployment} failed ({why}); logs in {self.cfg.log_dir}\n"
                                   f"{self.exits()}")
            time.sleep(0.2)

    def rest(self, path: str, timeout_s: float = 60.0) -> Any:
        """GET `path` (e.g. /api/v1/tasks) from the orchestrator's REST API and decode its JSON body."""
        with urllib.request.urlopen(f"http://127.0.0.1:{self.cfg.port}{path}", timeout=timeout_s) as r:
            return json.loads(r.read())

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
        if self._secrets is not None:
            shutil.rmtree(self._secrets, ignore_errors=True)
            self._secrets = None

    def __enter__(self) -> Stack:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)  # the child and anything it started (the twin's workers)


RESTARTED_ON_FAILURE = ("orchestrator",)  # it exits non-zero when its controller dies; it takes the run up again
MAX_RESTARTS = 5


def _twin_method(name: str) -> MethodSpec:
    """A method `twinloop up` can run (argparse type: a bad name is a usage error)."""
    try:
        spec = parse_method(name)
    except ScenarioError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if spec.offline:
        raise argparse.ArgumentTypeError(f"{spec.name} needs an online run's agents: use `twinloop experiment`")
    return spec


def _up(args: argparse.Namespace) -> int:
    try:  # the method's learning rows learn with --policy
        method = parse_method(args.method.name, args.policy)
    except (ScenarioError, PolicyError) as exc:
        print(f"twinloop up: {exc}", file=sys.stderr)
        return 2
    cfg = StackConfig(scenario=args.scenario, time_scale=args.time_scale, seed=args.seed, clock=args.clock,
                      speed=args.speed, vehicle_hosts=args.vehicle_hosts, host_capacity=args.host_capacity,
                      zenoh_port=args.zenoh_port, port=args.port, deployment=args.deployment,
                      method=method.name, policy=method.policy, learning=method.learning,
                      out_dir=args.out, log_dir=args.log_dir,
                      insecure=args.insecure)
    if args.insecure:
        log.warning("--insecure: the Zenoh router takes any client, and every client may send anything")
    stack = Stack(cfg)
    stopping = {"now": False}

    def on_signal(signum, frame):  # noqa: ARG001
        stopping["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    stack.start()
    print(f"TwinLoop is up: REST http://127.0.0.1:{args.port} (docs at /docs), Zenoh {stack.endpoint}, "
          f"deployment {args.deployment}, {stack.n_hosts} vehicle host(s), clock {args.clock}", flush=True)
    restarts = dict.fromkeys(RESTARTED_ON_FAILURE, 0)
    try:
        while not stopping["now"]:
            dead = [n for n, ok in stack.alive().items() if not ok]
            again = [n for n in dead if n in restarts and stack.procs[n].returncode != 0 and restarts[n] < MAX_RESTARTS]
            for name in again:  # as compose's `restart: on-failure` does
                restarts[name] += 1
                print(f"{name} exited with {stack.procs[name].returncode}: started again "
                      f"({restarts[name]} of {MAX_RESTARTS})", file=sys.stderr)
                stack.restart(name)
            if dead := [n for n in dead if n not in again]:
                print(f"process(es) exited: {', '.join(dead)}; stopping", file=sys.stderr)
                break
            time.sleep(0.5)
    finally:
        stack.stop()
        print("stopped; no process left", flush=True)
    return 0


def add_up_command(sub: argparse._SubParsersAction) -> None:
    """`twinloop up` (registered as `up` under twinloop.commands)."""
    up = sub.add_parser("up", help="run the whole stack as local processes (Ctrl-C stops everything)")
    up.add_argument("--scenario", default="reference")
    up.add_argument("--time-scale", type=float, default=1.0)
    up.add_argument("--seed", type=int, default=1)
    up.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    up.add_argument("--speed", type=float, default=1.0, help="realtime: simulated seconds per wall second")
    up.add_argument("--vehicle-hosts", type=int, default=2)
    up.add_argument("--host-capacity", type=int, default=0,
                    help="vehicles per host (0: no limit); with C > 0, enough hosts for the largest fleet start")
    up.add_argument("--method", default="online", type=_twin_method,
                    help="a method of `twinloop experiment` (dt-k1, dt-multi-k2, exploit-250, dt-detect, random, ...): "
                         "its policy and what the twin does by itself; online (default): REST triggers only")
    up.add_argument("--policy", default=DEFAULT_POLICY,
                    help="the registered policy a learning method learns with (twinloop.policies)")
    up.add_argument("--port", type=int, default=8080, help="REST port of the orchestrator")
    up.add_argument("--zenoh-port", type=int, default=7447)
    up.add_argument("--deployment", default="default")
    up.add_argument("--out", default=None, help="the orchestrator writes the run's outputs here at the end (run.json last)")
    up.add_argument("--log-dir", default=None, help="one log file per process")
    up.add_argument("--insecure", action="store_true",
                    help="debugging only: no Zenoh credentials and no access rules (any client may send anything)")
    up.set_defaults(fn=_up)
