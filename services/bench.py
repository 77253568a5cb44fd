"""The benchmarks that start services (a stack, a router, echo processes, the Compose deployment or two sites).

Registered under the `twinloop.benchmarks` entry-point group (pyproject.toml), so `twinloop bench` runs them
next to the core's own (twinloop/bench.py); each returns one JSON-able dict with its `name`.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import yaml

from services.common import Credentials, Service, open_router
from services.engine import run_on_services
from services.launcher import Stack, StackConfig, free_port
from services.router.credentials import write_credentials
from twinloop import __version__
from twinloop.inprocess import run_method
from twinloop.layout import Layout
from twinloop.methods import parse_method
from twinloop.scenario import load_scenario, parse_scenario


def _pct(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else float("nan")


def _config(out: Path, **kw) -> StackConfig:
    """A benchmark's stack: its own ports and deployment, the PT's timings and the logs under out."""
    return StackConfig(zenoh_port=free_port(), port=free_port(), deployment=f"bench-{int(time.time() * 1e3)}",
                       timings=str(out / "timings.json"), log_dir=str(out / "logs"), **kw)


def _stack_run(out: Path, **kw) -> dict:
    """Run one stack to the end (lockstep unless told otherwise) and return the PT's timings."""
    with Stack(_config(out, **kw)) as stack:
        stack.wait_for(out / "timings.json")
    return json.loads((out / "timings.json").read_text())


def bench_decision_rtt(time_scale: float = 0.1, vehicle_hosts: int = 2, floor: bool = True) -> dict:
    """Per tick with tasks: decisions (hosts), offloads (RSUs) and outcomes (learning) over Zenoh; with `floor`,
    `zenoh_floor` is measured right after in the same run and the round trip is reported as a ratio to it (on a
    shared 2-core machine an absolute figure moves with the load, the ratio much less)."""
    with tempfile.TemporaryDirectory() as tmp:
        t = _stack_run(Path(tmp), scenario="reference", time_scale=time_scale, vehicle_hosts=vehicle_hosts,
                       twin=False, orchestrator=False, start_held=False)
    rows = [dict(zip(t["columns"], r, strict=True)) for r in t["rows"]]
    rtt = [r["decide_ms"] + r["offload_ms"] for r in rows]  # task issued -> decision -> RSU reply
    out = {"name": "decision_rtt", "time_scale": time_scale, "vehicle_hosts": vehicle_hosts, "ticks_with_tasks": len(rows),
           "rsu_resyncs": t.get("rsu_resyncs"),
           "rtt_ms_median": round(_pct(rtt, 50), 3), "rtt_ms_p99": round(_pct(rtt, 99), 3)}
    for name in ("decide", "offload", "outcome"):
        out[f"{name}_ms_median"] = round(_pct([r[f"{name}_ms"] for r in rows], 50), 3)
        out[f"{name}_ms_p99"] = round(_pct([r[f"{name}_ms"] for r in rows], 99), 3)
    if floor:
        f = bench_zenoh_floor()
        out["floor_ms_median"], out["floor_ms_p99"] = f["both_legs_ms_median"], f["both_legs_ms_p99"]
        out["ratio_to_floor_median"] = round(out["rtt_ms_median"] / f["both_legs_ms_median"], 3)
        out["ratio_to_floor_p99"] = round(out["rtt_ms_p99"] / f["both_legs_ms_p99"], 3)
        out["target_ratio_p99"] = 1.5
    return out


def bench_insider(time_scale: float = 0.1, vehicle_hosts: int = 2, repeats: int = 3) -> dict:
    """Per tick with tasks, decisions + offloads + outcomes: an undisturbed lockstep run, then the same run while an
    insider with the host role's credentials and RSU 1's holds every host's and RSU 1's queries unanswered
    (wildcard queryables), declares host tokens that are no key chunk and floods 5,000 claims. The issue's bound:
    the insider's median at most 2x the undisturbed one (the PT takes each reply from the session bound to the
    name as it arrives, so a held query costs nothing). `repeats` pairs, one after the other; their median."""
    medians: dict[bool, list[float]] = {False: [], True: []}
    held = 0
    for _ in range(repeats):
        for disturbed in (False, True):
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp)
                with Stack(_config(out, scenario="reference", time_scale=time_scale, vehicle_hosts=vehicle_hosts,
                                   twin=False, orchestrator=False, start_held=False)) as stack:
                    insiders, queries = _insider(stack) if disturbed else ([], [])
                    try:
                        stack.wait_for(out / "timings.json")
                    finally:
                        held = max(held, len(queries))
                        for svc in insiders:
                            svc.close()
                t = json.loads((out / "timings.json").read_text())
            rows = [dict(zip(t["columns"], r, strict=True)) for r in t["rows"]]
            medians[disturbed].append(_pct([r["decide_ms"] + r["offload_ms"] + r["outcome_ms"] for r in rows], 50))
    ratios = [a / c for a, c in zip(medians[True], medians[False], strict=True)]
    return {"name": "insider", "time_scale": time_scale, "vehicle_hosts": vehicle_hosts, "repeats": repeats,
            "queries_held": held, "tick_ms_median_undisturbed": [round(m, 3) for m in medians[False]],
            "tick_ms_median_insider": [round(m, 3) for m in medians[True]],
            "ratio_median": round(float(np.median(ratios)), 3), "target_ratio_median": 2.0}


def _insider(stack: Stack) -> tuple[list[Service], list]:
    """A host-role session and one of RSU 1's identity that hold every query they can declare for unanswered
    (the sessions, and the queries held)."""
    host = Service("insider-host", stack.endpoint, stack.cfg.deployment, stack.credentials("host"))
    rsu = Service("insider-rsu", stack.endpoint, stack.cfg.deployment, stack.credentials("rsu1"))
    held: list = []
    k = host.keys
    for verb in ("assign", "release", "decide", "outcome"):
        host.session.declare_queryable(f"{k.root}/host/*/{verb}", held.append)
    host.session.declare_queryable(k.agent_state_all, held.append)
    for key in (k.rsu_offload(1), k.rsu_event(1), k.rsu_status(1)):
        rsu.session.declare_queryable(key, held.append)
    for name in ("bad name", "*"):
        host.token(f"{k.root}/alive/host/{name}")
    for i in range(5000):
        host.claim("host", f"flood{i}")
    return [host, rsu], held


def _echo_leg(client: Service, which, payload: bytes) -> list[bytes]:
    """One leg: query every echo process in `which` at once, then collect their answers."""
    calls = [(client.keys.bench_echo(int(j)), client.start_request(client.keys.bench_echo(int(j)), payload))
             for j in which]
    return [b for key, replies in calls for b in client.collect(key, replies, None)]


def bench_zenoh_floor(rounds: int = 2000, processes: int = 18, cadence_ms: float = 10.0) -> dict:
    """The messaging floor under `decision_rtt`: the same two legs per tick with handlers that do nothing.
    An embedded router (as `twinloop up`) and `processes` idle echo processes (services/echo.py, standing
    for the stack's RSUs and hosts); per round, leg 1 queries 2 of them at once with 1 kB (the hosts'
    DecideRequests), then leg 2 queries 3 others at once with 100 B (the RSUs' offloads); rounds are
    `cadence_ms` apart, so every process sleeps between them as in the stack. Whatever `decision_rtt`
    measures above this is the services' own work."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    deployment = f"floor-{os.getpid()}"
    router = open_router(endpoint)
    procs = [subprocess.Popen([sys.executable, "-m", "services.echo", "--index", str(i), "--zenoh", endpoint,
                               "--deployment", deployment, "--log", "WARNING"]) for i in range(processes)]
    client = None
    try:
        client = Service("bench", endpoint, deployment)
        client.wait_alive(client.keys.alive_all("echo"), processes)
        rng = np.random.default_rng(0)
        decide, offload = b"d" * 1000, b"o" * 100
        legs: list[tuple[float, float]] = []
        for r in range(rounds + 100):  # the first 100 rounds warm up
            first, second = np.split(rng.choice(processes, 5, replace=False), [2])
            t0 = time.perf_counter()
            got = _echo_leg(client, first, decide)
            t1 = time.perf_counter()
            got += _echo_leg(client, second, offload)
            t2 = time.perf_counter()
            if got != [decide] * 2 + [offload] * 3:
                raise RuntimeError(f"zenoh_floor: round {r}: wrong or missing echoes")
            if r >= 100:
                legs.append((1e3 * (t1 - t0), 1e3 * (t2 - t1)))
            time.sleep(cadence_ms / 1e3)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=10)
        if client is not None:
            client.close()
        router.close()
    one, two = np.array(legs).T
    both = one + two
    out = {"name": "zenoh_floor", "processes": processes, "rounds": rounds, "cadence_ms": cadence_ms}
    for name, v in (("leg1_2x1kB", one), ("leg2_3x100B", two), ("both_legs", both)):
        out[f"{name}_ms_median"] = round(_pct(v, 50), 3)
        out[f"{name}_ms_p99"] = round(_pct(v, 99), 3)
    return out


def bench_snapshot_sync(time_scale: float = 0.2, vehicle_hosts: int = 2) -> dict:
    """Twin snapshot and sync of every agent (65 in phase 1) over Zenoh, scheduled k=1."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        with Stack(_config(Path(tmp), scenario="reference", time_scale=time_scale, vehicle_hosts=vehicle_hosts,
                           method="dt-k1", out_dir=str(out))) as stack:
            stack.wait_for(out / "run.json")  # the orchestrator writes it last, once the run is over
            jobs = stack.rest("/api/v1/twin/jobs")
    twins = [j["twin"] for j in jobs if j.get("twin")]
    return {"name": "snapshot_sync", "time_scale": time_scale, "jobs": len(twins),
            "agents": [t["vehicles"] for t in twins], "sync_carries": "full (reference scenario)",
            "snapshot_MB": [round(t["snapshot_bytes"] / 1e6, 1) for t in twins],
            "snapshot_s": [round(t["snapshot_wall_s"], 3) for t in twins],
            "sync_s": [round(t["sync_wall_s"], 3) for t in twins], "target_s": 1.0}


def bench_services_ratio(time_scale: float = 1.0, vehicle_hosts: int = 2) -> dict:
    """Online over the whole stack (lockstep) against the in-process engine: wall-time ratio."""
    sc = load_scenario("reference").scaled(time_scale)
    spec = parse_method("online")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_method(sc, spec, 1, time_scale, Path(tmp))
        inproc = time.perf_counter() - t0
        svc = run_on_services("reference", sc, spec, 1, time_scale, Path(tmp), Path(tmp) / "svc",
                              vehicle_hosts=vehicle_hosts)
    return {"name": "services_ratio", "sim_s": sc.duration_s, "inprocess_wall_s": round(inproc, 1),
            "services_wall_s": round(svc.wall_s, 1), "ratio": round(svc.wall_s / inproc, 2), "target_ratio": 3.0,
            "note": "services wall includes starting 21 processes"}


def _fleet_scenario(folder: Path, n: int, phases: list[tuple[str, float, float, bool]]) -> tuple[Path, dict]:
    """The reference scenario with phase 1's conditions, N vehicles and the given (name, start, end, twin
    triggers) phases, written as a scenario file in `folder`."""
    data = load_scenario("reference").model_dump(mode="json")
    data["name"] = f"fleet{n}"
    data["phases"] = [{**data["phases"][1], "name": name, "start_s": start, "end_s": end, "vehicles": n,
                       "twin_triggers": triggers} for name, start, end, triggers in phases]
    path = folder / "fleet.yaml"
    path.write_text(yaml.safe_dump(data))
    return path, data


def all_learning_by(sc_data: dict, n: int, quantile: float = 0.99, draws: int = 400) -> float:
    """Simulated seconds by which all `n` vehicles of phase 0 have had learning_starts tasks (so every agent
    learns from each task), at `quantile` over seeded draws of the Poisson arrivals (first task, then one per
    arrival mean)."""
    phase, tasks, k = sc_data["phases"][0], sc_data["tasks"], sc_data["agent"]["learning_starts"]
    first = tasks.get("first_task_mean_s") or phase["arrival_mean_s"]
    rng = np.random.default_rng(0)
    t = rng.exponential(first, (draws, n)) + rng.gamma(k - 1, phase["arrival_mean_s"], (draws, n)) if k > 1 else \
        rng.exponential(first, (draws, n))
    return float(np.quantile(t.max(axis=1), quantile))


def _steady_window(t: dict, n: int) -> dict:
    """The ticks after every one of the `n` vehicles passed learning_starts (the PT's `learners` column)."""
    rows = [dict(zip(t["columns"], r, strict=True)) for r in t["rows"]]
    first = next((r["tick"] for r in rows if r["learners"] >= n), None)
    if first is None:
        return {"all_learning_at_s": None, "steady_s": 0.0}
    steady = [r for r in rows if r["tick"] >= first]
    tick_ms = [r["decide_ms"] + r["offload_ms"] + r["outcome_ms"] for r in steady]
    return {"all_learning_at_s": round(first * t["step_s"], 1), "steady_s": round(t["sim_s"] - first * t["step_s"], 1),
            "steady_tasks_per_s": round(sum(r["tasks"] for r in steady) / max(t["sim_s"] - first * t["step_s"], 1e-9), 1),
            "steady_late_ticks": sum(r["behind_ms"] > 0 for r in steady),
            "steady_tick_ms_median": round(_pct(tick_ms, 50), 1), "steady_tick_ms_p99": round(_pct(tick_ms, 99), 1),
            "steady_outcome_ms_p99": round(_pct([r["outcome_ms"] for r in steady], 99), 1)}


def bench_fleet_realtime(sizes: tuple[int, ...] = (250, 500, 1000), sim_s: float = 60.0,
                         vehicle_hosts: int = 2, steady_s: float = 0.0) -> dict:
    """Realtime clock at 1x: per fleet size, how far the stack falls behind the wall clock. With `steady_s`, each
    run lasts until every agent learns from each task (`all_learning_by`) plus `steady_s`, and the figures of that
    steady window are reported next to the whole run's."""
    results = []
    for n in sizes:
        with tempfile.TemporaryDirectory() as tmp:
            probe = _fleet_scenario(Path(tmp), n, [("fleet", 0.0, 1.0, False)])[1]
            length = math.ceil(all_learning_by(probe, n)) + steady_s if steady_s > 0 else sim_s
            path, data = _fleet_scenario(Path(tmp), n, [("fleet", 0.0, length, False)])
            t = _stack_run(Path(tmp), scenario=str(path), clock="realtime", speed=1.0, vehicle_hosts=vehicle_hosts,
                           twin=False, orchestrator=False, start_held=False)
        rows = [dict(zip(t["columns"], r, strict=True)) for r in t["rows"]]
        tick_ms = [r["decide_ms"] + r["offload_ms"] + r["outcome_ms"] for r in rows]
        tasks = [r["tasks"] for r in rows]
        results.append({"vehicles": n, "sim_s": t["sim_s"], "wall_s": round(t["run_wall_s"], 1),
                        "tasks": int(sum(tasks)), "tasks_per_s": round(sum(tasks) / t["sim_s"], 1),
                        "expected_tasks_per_s": round(n / data["phases"][0]["arrival_mean_s"], 1),
                        "realtime_factor": round(t["sim_s"] / t["run_wall_s"], 3), "late_ticks": t["late_ticks"],
                        "late_decisions": t["late_decisions"], "tick_ms_median": round(_pct(tick_ms, 50), 1),
                        "tick_ms_p99": round(_pct(tick_ms, 99), 1), "tick_budget_ms": 1e3 * t["step_s"],
                        **(_steady_window(t, n) if steady_s > 0 else {})})
        print(json.dumps({"name": "fleet_realtime.partial", **results[-1]}), flush=True)
    keeps_up = [r["vehicles"] for r in results if r["realtime_factor"] >= 0.98]
    return {"name": "fleet_realtime", "vehicle_hosts": vehicle_hosts, "steady_s": steady_s, "runs": results,
            "largest_at_1x": max(keeps_up) if keeps_up else 0, "target_vehicles": 500}


def bench_twin_cycle(sizes: tuple[int, ...] = (250, 500, 1000), warm_s: float = 400.0, t_dt_s: float = 500.0,
                     vehicle_hosts: int = 2) -> dict:
    """One full twin cycle (snapshot, T_DT of training, sync) over the lockstep stack per fleet size: N vehicles
    learn for `warm_s` (past learning_starts), one scheduled trigger 25.5 s into the next phase; the time of each
    part and the bytes moved (the snapshot's full states; a sync carries the scenario's `sync_carries`)."""
    results = []
    for n in sizes:
        with tempfile.TemporaryDirectory() as tmp:
            end = warm_s + 25.5 + t_dt_s / 25.0 + 10.0  # the sync lands T_DT / speedup after the trigger
            path, data = _fleet_scenario(Path(tmp), n, [("warm", 0.0, warm_s, False), ("cycle", warm_s, end, True)])
            out = Path(tmp) / "out"
            t0 = time.perf_counter()
            with Stack(_config(Path(tmp), scenario=str(path), vehicle_hosts=vehicle_hosts, method=f"dt-k1-{t_dt_s:g}",
                               out_dir=str(out))) as stack:
                stack.wait_for(out / "run.json")
                jobs = stack.rest("/api/v1/twin/jobs")
            wall = time.perf_counter() - t0
        twin = next(j["twin"] for j in jobs if j.get("twin"))
        weights_mb = 2 * Layout.of(parse_scenario(data)).size * 4 / 1e6  # online + target, float32: what a weights-only sync carries
        results.append({"vehicles": n, "agents_snapshotted": twin["vehicles"], "synced": twin["synced_agents"],
                        "snapshot_s": round(twin["snapshot_wall_s"], 2), "train_s": round(twin["train_wall_s"], 1),
                        "sync_s": round(twin["sync_wall_s"], 2), "snapshot_MB": round(twin["snapshot_bytes"] / 1e6, 1),
                        "weights_only_MB": round(twin["vehicles"] * weights_mb, 1),
                        "train_sim_s_per_wall_s": round(t_dt_s / max(twin["train_wall_s"], 1e-9), 1),
                        "run_wall_s": round(wall, 1)})
        print(json.dumps({"name": "twin_cycle.partial", **results[-1]}), flush=True)
    return {"name": "twin_cycle", "t_dt_s": t_dt_s, "warm_s": warm_s, "sync_carries": data["twin"]["sync_carries"],
            "runs": results}


def bench_compose(repeats: int = 3, vehicle_agents: int = 3) -> dict:
    """`docker compose up` on the real engine: seconds to ready (every health check passing: `--wait`)
    and to the first simulated second (REST status), `down -v` time, and the image sizes. Needs
    `make images` first (it measures the stack, not the build); without them it reports itself skipped, so
    that `twinloop bench` (all, in name order: compose comes first) goes on to the others."""
    if shutil.which("docker") is None:
        return {"name": "compose", "skipped": "no docker CLI"}
    root = Path(__file__).resolve().parents[1]
    sizes = {}
    for image in ("core", "agent", "router"):
        tag = f"twinloop/{image}:{__version__}"
        out = subprocess.run(["docker", "image", "inspect", "-f", "{{.Size}}", tag], capture_output=True, text=True)
        if out.returncode != 0:
            return {"name": "compose", "skipped": f"no image {tag}; run `make images` first"}
        sizes[image] = round(int(out.stdout) / 1e9, 2)
    ready, first_tick, down = [], [], []
    secrets = Path(tempfile.mkdtemp(prefix="twinloop-bench-secrets-"))  # the REST token and Zenoh credentials
    (secrets / "rest_token").write_text(f"bench-{os.urandom(16).hex()}\n")
    (secrets / "rest_token").chmod(0o644)
    write_credentials(secrets)
    for _ in range(repeats):
        port = free_port()
        env = {**os.environ, "TWINLOOP_PROJECT": "twinloop-bench", "TWINLOOP_PORT": str(port),
               "TWINLOOP_ZENOH_PORT": str(free_port()), "TWINLOOP_METHOD": "online", "TWINLOOP_SECRETS_DIR": str(secrets)}
        compose = ["docker", "compose", "--project-directory", str(root)]
        t0 = time.perf_counter()
        subprocess.run([*compose, "up", "-d", "--scale", f"vehicle_agent={vehicle_agents}", "--wait"],
                       env=env, check=True, capture_output=True)
        ready.append(time.perf_counter() - t0)
        while time.perf_counter() - t0 < 300:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/status", timeout=5) as r:
                    if json.loads(r.read())["clock"]["t"] > 0:
                        break
            except Exception:  # not answering yet
                pass
            time.sleep(0.1)
        first_tick.append(time.perf_counter() - t0)
        t1 = time.perf_counter()
        subprocess.run([*compose, "down", "-v"], env=env, check=True, capture_output=True)
        down.append(time.perf_counter() - t1)
    return {"name": "compose", "vehicle_agents": vehicle_agents, "repeats": repeats,
            "up_to_ready_s": round(statistics.median(ready), 1), "up_to_first_tick_s": round(statistics.median(first_tick), 1),
            "down_s": round(statistics.median(down), 1), "image_size_gb": sizes}




ROOT = Path(__file__).resolve().parents[1]
EDGE_ROUTER_NAME = "twinloop-edge"  # the edge router's name on the link network, in its certificate


def _docker(*args: str, env: dict | None = None, timeout: float = 600, check: bool = True) -> str:
    out = subprocess.run(["docker", *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    if check and out.returncode != 0:
        raise RuntimeError(f"docker {' '.join(args)} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    return out.stdout


class TwoSites:
    """docs/deployment.md's two sites on one Docker engine: the edge (compose.yaml's router, PT, RSUs, vehicle
    agents) and the twin's site (compose.twin-site.yaml), each a compose project on its own network; the two
    routers also join `link` (a third network, the only one they share: `cut` and `mend` it), the edge's by
    EDGE_ROUTER_NAME, which `secrets` (one folder for both, with the REST token) names in its certificate.
    `linked=False`: the same services in one project, one router (what the link is compared against)."""

    def __init__(self, secrets: Path, env: dict, tag: str, linked: bool = True, vehicle_agents: int = 3):
        self.secrets, self.token = secrets, (secrets / "rest_token").read_text().strip()
        self.port, self.edge_zenoh_port, self.linked = free_port(), free_port(), linked
        self.link, self.vehicle_agents = f"{tag}link", vehicle_agents
        common = {**os.environ, **env, "TWINLOOP_SECRETS_DIR": str(secrets)}
        links = secrets.parent / f"{tag}-links"
        links.mkdir(parents=True, exist_ok=True)
        (links / "edge.yaml").write_text(json.dumps({  # compose reads JSON as YAML
            "services": {"router": {"networks": {"default": {}, "link": {"aliases": [EDGE_ROUTER_NAME]}}}},
            "networks": {"link": {"external": True, "name": self.link}}}))
        (links / "twin.yaml").write_text(json.dumps({
            "services": {"router": {"networks": {"default": {}, "link": {}}}},
            "networks": {"link": {"external": True, "name": self.link}}}))
        twin_port = str(self.port)
        self.edge = ({**common, "TWINLOOP_ZENOH_PORT": str(self.edge_zenoh_port),
                      "TWINLOOP_PORT": str(free_port()) if linked else twin_port},
                     ["-p", f"{tag}edge", "-f", "compose.yaml", *(["-f", str(links / "edge.yaml")] if linked else [])])
        self.twin = ({**common, "TWINLOOP_ZENOH_PORT": str(free_port()), "TWINLOOP_PORT": twin_port,
                      "TWINLOOP_EDGE_ROUTER": f"tls/{EDGE_ROUTER_NAME}:7447"},
                     ["-p", f"{tag}twin", "-f", "compose.yaml", "-f", "compose.twin-site.yaml", "-f",
                      str(links / "twin.yaml")])
        self.projects = [f"{tag}edge", f"{tag}twin"] if linked else [f"{tag}edge"]

    @staticmethod
    def write_secrets(folder: Path) -> Path:
        """A fresh secrets folder for both sites: the REST token and every Zenoh credential (the edge router's
        certificate names EDGE_ROUTER_NAME)."""
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        (folder / "rest_token").write_text(f"sites-{os.urandom(16).hex()}\n")
        (folder / "rest_token").chmod(0o644)
        write_credentials(folder, router_names=(EDGE_ROUTER_NAME,))
        return folder

    def compose(self, site: tuple[dict, list[str]], *args: str, check: bool = True) -> str:
        env, files = site
        return _docker("compose", *files, *args, env=env, check=check)

    def up(self) -> None:
        scale = ["--scale", f"vehicle_agent={self.vehicle_agents}"]
        if not self.linked:
            self.compose(self.edge, "up", "-d", *scale, "--wait", "--wait-timeout", "300")
            return
        _docker("network", "create", self.link)
        self.compose(self.edge, "up", "-d", *scale, "router", "pt_simulator", "rsu_server", "vehicle_agent")
        self.compose(self.twin, "up", "-d", "--wait", "--wait-timeout", "300", "router", "digital_twin", "orchestrator")

    def down(self) -> None:
        for site in ((self.twin, self.edge) if self.linked else (self.edge,)):
            self.compose(site, "down", "-v", "--timeout", "30", check=False)
        if self.linked:
            _docker("network", "rm", self.link, check=False)

    def twin_router(self) -> str:
        return self.compose(self.twin, "ps", "-q", "router").strip()

    def cut(self) -> None:
        _docker("network", "disconnect", self.link, self.twin_router())

    def mend(self) -> None:
        _docker("network", "connect", self.link, self.twin_router())

    def rest(self, path: str, body: dict | None = None) -> tuple[int, dict]:
        request = urllib.request.Request(f"http://127.0.0.1:{self.port}{path}", method="POST" if body else "GET",
                                         data=None if body is None else json.dumps(body).encode(),
                                         headers={"Content-Type": "application/json",
                                                  "Authorization": f"Bearer {self.token}"})
        try:
            with urllib.request.urlopen(request, timeout=10) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"{}")
        except OSError:
            return 0, {}

    def status(self) -> dict:
        code, body = self.rest("/api/v1/status")
        return body if code == 200 else {}

    def trigger(self, reason: str, t_dt_s: float = 20.0) -> str:
        code, accepted = self.rest("/api/v1/twin/trigger", {"t_dt_s": t_dt_s, "reason": reason})
        if code != 202:
            raise RuntimeError(f"the trigger was refused ({code}): {accepted}")
        return accepted["job_id"]

    def job(self, job_id: str) -> dict:
        return self.rest(f"/api/v1/twin/jobs/{job_id}")[1]

    def wait_job(self, job_id: str, timeout_s: float) -> dict:
        """The job once synced or failed; RuntimeError after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if (job := self.job(job_id)).get("state") in ("synced", "failed"):
                return job
            time.sleep(0.5)
        raise RuntimeError(f"job {job_id} neither synced nor failed within {timeout_s:g} s")

    def edge_client(self) -> Service:
        """A client of the edge's router through its published port (the orchestrator's credentials)."""
        zenoh_dir = self.secrets / "zenoh"
        return Service("probe", f"tls/127.0.0.1:{self.edge_zenoh_port}", "default", Credentials(
            "orchestrator", (zenoh_dir / "orchestrator").read_text().strip(), str(zenoh_dir / "ca.pem"),
            str(zenoh_dir / "orchestrator.key"), str(zenoh_dir / "orchestrator.pem")))


def bench_sites(repeats: int = 3, time_scale: float = 0.2, speed: float = 2.0) -> dict:
    """A twin job's snapshot and sync of the paper scenario's phase-1 fleet (65 agents) across two linked sites
    (TwoSites), against the same job on one site: the link's cost. Per deployment, `repeats` jobs of T_DT 20
    simulated s in phase 1, one after another; medians. Needs `make images` (skipped without them)."""
    if shutil.which("docker") is None:
        return {"name": "sites", "skipped": "no docker CLI"}
    for image in ("core", "agent", "router"):
        if subprocess.run(["docker", "image", "inspect", f"twinloop/{image}:{__version__}"],
                          capture_output=True).returncode != 0:
            return {"name": "sites", "skipped": f"no image twinloop/{image}:{__version__}; run `make images` first"}
    sc = load_scenario("paper").scaled(time_scale)
    phase1 = sc.phases[1]
    env = {"TWINLOOP_SCENARIO": "paper", "TWINLOOP_TIME_SCALE": str(time_scale), "TWINLOOP_CLOCK": "realtime",
           "TWINLOOP_SPEED": str(speed), "TWINLOOP_METHOD": "online"}
    out: dict = {"name": "sites", "repeats": repeats, "fleet": phase1.vehicles, "t_dt_s": 20.0}
    with tempfile.TemporaryDirectory(prefix="twinloop-bench-sites-") as tmp:
        secrets = TwoSites.write_secrets(Path(tmp) / "secrets")
        for linked in (False, True):
            sites = TwoSites(secrets, env, f"tlbench{os.getpid()}{'l' if linked else 's'}", linked=linked)
            jobs = []
            sites.up()
            try:
                deadline = time.monotonic() + 600
                while not ((s := sites.status()) and s["clock"]["t"] > phase1.start_s + 10 and
                           len(s["vehicles"]) == phase1.vehicles):
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"sites: no phase-1 fleet of {phase1.vehicles} within 600 s")
                    time.sleep(0.5)
                for i in range(repeats):
                    job = sites.wait_job(sites.trigger(f"bench {i}"), 300)
                    if job["state"] != "synced":
                        raise RuntimeError(f"sites: job {job['job_id']} failed: {job['error']}")
                    jobs.append(job["twin"])
            finally:
                sites.down()
            key = "two_sites" if linked else "one_site"
            out[key] = {"agents": [j["vehicles"] for j in jobs],
                        "snapshot_MB": round(statistics.median(j["snapshot_bytes"] for j in jobs) / 1e6, 1),
                        "snapshot_s": round(statistics.median(j["snapshot_wall_s"] for j in jobs), 3),
                        "sync_MB": round(statistics.median(j["sync_bytes"] for j in jobs) / 1e6, 1),
                        "sync_s": round(statistics.median(j["sync_wall_s"] for j in jobs), 3)}
    for part in ("snapshot_s", "sync_s"):
        out[f"{part.removesuffix('_s')}_ratio"] = round(out["two_sites"][part] / out["one_site"][part], 2)
    return out


def _rss_mb(dep: str) -> dict[str, float]:
    """Resident memory of every process of deployment `dep`, by service name (rsu3, host0, pt, ...)."""
    out = subprocess.run(["ps", "-eww", "-o", "pid=,rss=,args="], capture_output=True, text=True).stdout
    rss = {}
    for line in out.splitlines():
        pid, kb, *args = line.split()
        if f" --deployment {dep} " not in f"{line} " or "-m" not in args:
            continue
        module = args[args.index("-m") + 1].removeprefix("services.")
        name = {"pt_simulator": "pt", "digital_twin": "twin"}.get(module, module)
        for flag in ("--server", "--host-id"):
            if flag in args:
                name = ("rsu" if flag == "--server" else "") + args[args.index(flag) + 1]
        if name == "rsu_server":
            name = "rsu-supervisor"
        rss[name] = rss.get(name, 0.0) + int(kb) / 1024
        del pid
    return rss


def bench_soak(sizes: tuple[int, ...] = (500,), wall_s: float = 1800.0, sample_s: float = 30.0,
               vehicle_hosts: int = 2) -> dict:
    """A long realtime run at 1x (every process of the stack, the orchestrator recording into its ledger, the
    twin idle): N learning vehicles for `wall_s` wall seconds, the resident memory of every process sampled
    every `sample_s`. Memory must be flat once every agent learns (replay buffers full): reported per process as
    the growth from the end of the first third of the run to its end, next to the late ticks and tick p99."""
    n = sizes[0]
    with tempfile.TemporaryDirectory() as tmp:
        path, _ = _fleet_scenario(Path(tmp), n, [("soak", 0.0, wall_s, False)])
        out = Path(tmp) / "out"
        cfg = _config(Path(tmp), scenario=str(path), clock="realtime", speed=1.0, vehicle_hosts=vehicle_hosts,
                      method="online", out_dir=str(out))
        samples: list[tuple[float, dict[str, float]]] = []
        with Stack(cfg) as stack:
            t0 = time.monotonic()
            while not (out / "run.json").exists():
                dead = [name for name, ok in stack.alive().items() if not ok]
                if dead or time.monotonic() - t0 > wall_s + 600:
                    raise RuntimeError(f"soak: stack failed ({dead or 'timeout'}); logs in {cfg.log_dir}")
                samples.append((time.monotonic() - t0, _rss_mb(cfg.deployment)))
                time.sleep(sample_s)
            ledger = json.loads((out / "run.json").read_text())["services"]["ledger"]
        t = json.loads((Path(tmp) / "timings.json").read_text())
    rows = [dict(zip(t["columns"], r, strict=True)) for r in t["rows"]]
    tick_ms = [r["decide_ms"] + r["offload_ms"] + r["outcome_ms"] for r in rows]
    third = next(i for i, (at, _) in enumerate(samples) if at >= samples[-1][0] / 3)
    per_process = {}
    for name in sorted(samples[-1][1]):
        series = [s[name] for _, s in samples[third:] if name in s]
        if series:
            per_process[name] = {"rss_mb_at_third": round(series[0], 1), "rss_mb_end": round(series[-1], 1),
                                 "rss_mb_max": round(max(series), 1), "growth_mb": round(series[-1] - series[0], 1)}
    growth = [p["growth_mb"] for p in per_process.values()]
    return {"name": "soak", "vehicles": n, "vehicle_hosts": vehicle_hosts, "wall_s": round(samples[-1][0], 1),
            "sim_s": t["sim_s"], "samples": len(samples), "late_ticks": t["late_ticks"],
            "late_decisions": t["late_decisions"], "tick_ms_median": round(_pct(tick_ms, 50), 1),
            "tick_ms_p99": round(_pct(tick_ms, 99), 1), "tasks": ledger["completed"],
            "unaccounted": ledger["unaccounted"], "rss_growth_mb_max": max(growth), "processes": per_process,
            "rss_total_mb_end": round(sum(samples[-1][1].values()), 1)}


def _read_stream(url: str, stop: threading.Event, events: list[int]) -> None:
    """A dashboard page's share of the server's work: its event stream, read to the end (reconnecting as the
    browser does); events[0] counts the events."""
    while not stop.is_set():
        try:
            with urllib.request.urlopen(url, timeout=10) as stream:
                for line in stream:
                    if line.startswith(b"data:"):
                        events[0] += 1
                    if stop.is_set():
                        return
        except OSError:
            stop.wait(1.0)


def bench_dashboard(repeats: int = 3, sizes: tuple[int, ...] = (250,), wall_s: float = 60.0,
                    vehicle_hosts: int = 2) -> dict:
    """What open dashboards cost the simulation: realtime runs at 1x of N learning vehicles (every process, the
    orchestrator recording), alternately with no page and with two pages' event streams open for the whole run;
    the PT's tick time (its three legs) per run, and the medians' ratio with / without."""
    n, runs = sizes[0], []
    for i in range(2 * repeats):
        pages = 2 if i % 2 else 0
        with tempfile.TemporaryDirectory() as tmp:
            path, _ = _fleet_scenario(Path(tmp), n, [("fleet", 0.0, wall_s, False)])
            cfg = _config(Path(tmp), scenario=str(path), clock="realtime", speed=1.0, vehicle_hosts=vehicle_hosts,
                          method="online", out_dir=str(Path(tmp) / "out"))
            stop, counts = threading.Event(), [[0] for _ in range(pages)]
            with Stack(cfg) as stack:
                readers = [threading.Thread(target=_read_stream, daemon=True, args=(
                    f"http://127.0.0.1:{cfg.port}/api/v1/dashboard/stream", stop, c)) for c in counts]
                for r in readers:
                    r.start()
                stack.wait_for(Path(tmp) / "timings.json")
                stop.set()
            t = json.loads((Path(tmp) / "timings.json").read_text())
        rows = [dict(zip(t["columns"], r, strict=True)) for r in t["rows"]]
        tick_ms = [r["decide_ms"] + r["offload_ms"] + r["outcome_ms"] for r in rows]
        runs.append({"pages": pages, "events_per_page": [c[0] for c in counts], "late_ticks": t["late_ticks"],
                     "tick_ms_median": round(_pct(tick_ms, 50), 2), "tick_ms_p99": round(_pct(tick_ms, 99), 2)})
        print(json.dumps({"name": "dashboard.partial", **runs[-1]}), flush=True)

    def median(pages: int, key: str) -> float:
        return statistics.median(r[key] for r in runs if r["pages"] == pages)

    return {"name": "dashboard", "vehicles": n, "wall_s": wall_s, "repeats": repeats, "runs": runs,
            **{f"{key}_{label}": median(p, key) for key in ("tick_ms_median", "tick_ms_p99")
               for p, label in ((0, "no_page"), (2, "two_pages"))},
            "tick_median_ratio": round(median(2, "tick_ms_median") / median(0, "tick_ms_median"), 3),
            "tick_p99_ratio": round(median(2, "tick_ms_p99") / median(0, "tick_ms_p99"), 3)}


def bench_pt_resume(replay_at_s: tuple[float, ...] = (500.0, 1500.0, 3000.0), repeats: int = 3,
                    time_scale: float = 0.1, kill_at_s: float = 200.0, checkpoint_every_s: float = 20.0) -> dict:
    """What a PT's resume costs: replaying the world (full-length reference, SUMO included) to a checkpoint's
    tick; writing and reading a checkpoint of 65 learning agents with real replay buffers; and, on the stack
    (lockstep Online, 2 hosts), the wall time from a killed PT's restart to its resumed run going on."""
    from proto import encode_agent_blob
    from proto.messages import RunInfo
    from services.pt_simulator.checkpoint import AgentCopy, PtCheckpoint, read_checkpoint, write_checkpoint
    from twinloop.bench import physical_snapshot
    from twinloop.world import World

    sc = load_scenario("reference")
    out: dict = {"name": "pt_resume", "repeats": repeats, "replay": {}}
    for at in replay_at_s:
        world = World(sc, 1)
        while world.t < at - 1e-9:
            world.advance()
            world.draw_tasks()
        state = world.capture()
        world.close()
        walls = []
        for _ in range(repeats):
            again = World(sc, 1)
            t0 = time.perf_counter()
            again.replay_to(state)
            walls.append(time.perf_counter() - t0)
            again.close()
        med = statistics.median(walls)
        out["replay"][f"{at:g}"] = {"ticks": state.tick, "wall_s_median": round(med, 3),
                                    "ms_per_tick": round(1e3 * med / state.tick, 3)}
    snap = physical_snapshot()
    agents = {vid: AgentCopy(encode_agent_blob(vid, 0, state), [1, 2, 3, 5, 0, 0])
              for vid, state in snap.agents.items()}
    world = World(sc, 1)
    capture = world.capture()
    world.close()
    cp = PtCheckpoint(info=RunInfo(deployment="bench", run_id="bench", scenario={}, seed=1), incarnation=0,
                      world=capture, holds=[], temperature=None, next_backup_t=0.0, counters={}, agents=agents)
    with tempfile.TemporaryDirectory() as tmp:
        writes, reads, size = [], [], 0
        for _ in range(repeats):
            t0 = time.perf_counter()
            size = write_checkpoint(tmp, cp)
            writes.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            read_checkpoint(tmp)
            reads.append(time.perf_counter() - t0)
    out["checkpoint"] = {"agents": len(agents), "mb": round(size / 1e6, 1),
                         "write_s_median": round(statistics.median(writes), 3),
                         "read_s_median": round(statistics.median(reads), 3)}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = _config(Path(tmp), scenario="reference", time_scale=time_scale, vehicle_hosts=2,
                      method="online", out_dir=str(Path(tmp) / "out"),
                      checkpoint_dir=str(Path(tmp) / "checkpoint"), checkpoint_every_s=checkpoint_every_s)
        with Stack(cfg) as stack:
            def clock() -> dict:
                try:
                    return stack.rest("/api/v1/status").get("clock", {})
                except OSError:  # 503 while the PT does not answer (HTTPError is an OSError)
                    return {}

            deadline = time.monotonic() + 1800
            while clock().get("t", 0.0) < kill_at_s and time.monotonic() < deadline:
                time.sleep(0.2)
            killed_at = clock().get("t")
            stack.kill("pt")
            t0 = time.perf_counter()
            stack.restart("pt")
            resumed = None
            while time.monotonic() < deadline:
                c = clock()
                if c.get("incarnation") == 1 and resumed is None:
                    resumed = c["t"]
                if resumed is not None and c.get("t", 0.0) > resumed:
                    break
                time.sleep(0.05)
            out["stack"] = {"time_scale": time_scale, "checkpoint_every_s": checkpoint_every_s,
                            "killed_at_s": killed_at, "resumed_at_s": resumed,
                            "restart_to_running_s": round(time.perf_counter() - t0, 2)}
            stack.wait_for(Path(tmp) / "out" / "run.json", timeout_s=1800)
        meta = json.loads((Path(tmp) / "out" / "run.json").read_text())
        out["stack"]["ledger"] = meta["services"]["ledger"]
        out["stack"]["incomplete"] = meta["services"]["incomplete"]
    return out
