"""`twinloop experiment`: methods x seeds on the in-process engine, then tasks.csv, tables, figures, run.json.

Each (method, seed) runs in its own worker process (libsumo: one simulation per process; DT methods start
one more process for the twin). Offline needs the checkpoint of the Online run with the same seed, so it
starts once that run has finished.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import platform
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from importlib import metadata
from pathlib import Path

import numpy as np
from tqdm import tqdm

from twinloop import __version__, report
from twinloop.engine import STREAM_AGENT, STREAM_MENTOR, STREAM_SUMO, STREAM_TWIN, STREAM_VEHICLE
from twinloop.methods import MethodResult, MethodSpec, parse_methods, run_method
from twinloop.scenario import Scenario, load_scenario


def _run_one(sc: Scenario, spec: MethodSpec, seed: int, time_scale: float, ckpt: Path, queue) -> MethodResult:
    import torch

    torch.set_num_threads(1)  # tiny per-agent matmuls: one thread per process is fastest on 2 cores
    key = f"{spec.name}/s{seed}"

    def progress(t: float) -> None:
        queue.put((key, t))

    result = run_method(sc, spec, seed, time_scale, ckpt, progress)
    queue.put((key, sc.duration_s))
    return result


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "twinloop": __version__}
    for name in ("numpy", "torch", "eclipse-sumo", "libsumo", "eclipse-zenoh", "msgpack", "pydantic"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_on_services(scenario: str, sc: Scenario, spec: MethodSpec, seed: int, time_scale: float, ckpt: Path,
                    work: Path, vehicle_hosts: int = 2, timeout_s: float = 7200.0,
                    backup_every_s: float = 0.0, late_host_at_s: float | None = None) -> MethodResult:
    """One (method, seed) over the whole Zenoh stack in lockstep; the same MethodResult as in-process.
    late_host_at_s: one more vehicle host joins once the run's clock passes this simulated time, so that
    vehicles move between hosts mid-run (which must not change a single result)."""
    from services.launcher import Stack, StackConfig
    from twinloop.world import TaskRecord

    run_dir = work / f"{spec.name}-seed{seed}"
    cfg = StackConfig(
        scenario=scenario, time_scale=time_scale, seed=seed, vehicle_hosts=vehicle_hosts,
        zenoh_port=free_port(), port=free_port(), deployment=f"exp-{spec.name}-{seed}",
        policy=spec.policy, learning=spec.learning, out_dir=str(run_dir), log_dir=str(run_dir / "logs"),
        orchestrator_mode="scheduled" if spec.k is not None else "manual", k=spec.k,
        t_dt_s=spec.t_dt_s * time_scale if spec.t_dt_s is not None else None, multi=spec.multi,
        exploit=spec.exploit, twin=True, backup_every_s=backup_every_s,
        temperature=sc.agent.temperature_min if spec.offline else None,
        preset_agents=str(ckpt / f"online-seed{seed}.msgpack") if spec.offline else None,
        save_agents=str(ckpt / f"online-seed{seed}.msgpack") if spec.name == "online" else None,
    )  # fmt: skip
    wall = time.perf_counter()
    with Stack(cfg) as stack:
        if late_host_at_s is not None:
            stack.add_host("host-late", join_at_s=late_host_at_s)
        deadline = time.monotonic() + timeout_s
        while not (run_dir / "events.json").exists():
            dead = [n for n, ok in stack.alive().items() if not ok]
            if dead or time.monotonic() > deadline:
                raise RuntimeError(f"{spec.name}/seed{seed}: stack failed ({dead or 'timeout'}); logs in {run_dir}/logs")
            time.sleep(0.2)
    wall = time.perf_counter() - wall
    tasks = report.read_tasks_csv(run_dir / "tasks.csv")
    records = [TaskRecord(float(tasks["sim_time"][i]), str(tasks["vehicle"][i]), int(tasks["task_id"][i]),
                          int(tasks["template"][i]), float(tasks["demand_cycles"][i]), float(tasks["data_bits"][i]),
                          int(tasks["action"][i]), float(tasks["latency_s"][i]), int(tasks["phase"][i]))
               for i in range(len(tasks["task_id"]))]
    meta = json.loads((run_dir / "events.json").read_text())
    return MethodResult(spec.name, seed, records, meta["events"], wall, meta["jobs"])


def run_experiment(
    scenario: str,
    methods: str,
    seeds: int,
    out_dir: Path,
    time_scale: float = 1.0,
    first_seed: int = 1,
    jobs: int = 2,
    show_progress: bool = True,
    engine: str = "inprocess",
) -> dict:
    base = load_scenario(scenario)
    sc = base.scaled(time_scale)
    specs = parse_methods(methods)
    if any(s.offline for s in specs) and not any(s.name == "online" for s in specs):
        specs = [parse_methods("online")[0], *specs]  # offline deploys the converged Online weights
    seed_list = list(range(first_seed, first_seed + seeds))
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt = out_dir / "checkpoints"
    ckpt.mkdir(exist_ok=True)

    jobs_todo = [(s, seed) for seed in seed_list for s in specs if not s.offline]
    jobs_todo.sort(key=lambda j: (j[0].name != "online", j[1]))  # Online first: Offline waits for it
    offline_waiting = [(s, seed) for seed in seed_list for s in specs if s.offline]
    results: dict[tuple[str, int], MethodResult] = {}

    if engine == "services":  # one stack at a time: each stack uses every core
        wall0 = time.perf_counter()
        order = [j for j in jobs_todo] + offline_waiting
        for spec, seed in tqdm(order, desc="services runs", disable=not show_progress, file=sys.stderr):
            results[(spec.name, seed)] = run_on_services(scenario, sc, spec, seed, time_scale, ckpt,
                                                         out_dir / "services")
        return write_outputs(base, sc, specs, seed_list, results, out_dir, time_scale,
                             time.perf_counter() - wall0, engine)

    ctx = mp.get_context("spawn")
    manager = ctx.Manager()
    queue = manager.Queue()
    bars: dict[str, tqdm] = {}
    stop = threading.Event()

    def draw() -> None:
        while not stop.is_set() or not queue.empty():
            try:
                key, t = queue.get(timeout=0.2)
            except Exception:
                continue
            if not show_progress:
                continue
            if key not in bars:
                bars[key] = tqdm(total=round(sc.duration_s), desc=f"{key:<18}", unit="sim-s", position=len(bars),
                                 leave=True, dynamic_ncols=True, file=sys.stderr)
            bars[key].update(round(t) - bars[key].n)

    drawer = threading.Thread(target=draw, daemon=True)
    drawer.start()
    wall0 = time.perf_counter()
    try:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            running: dict[Future, tuple[MethodSpec, int]] = {}
            for spec, seed in jobs_todo:
                running[pool.submit(_run_one, sc, spec, seed, time_scale, ckpt, queue)] = (spec, seed)
            while running:
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in done:
                    spec, seed = running.pop(fut)
                    results[(spec.name, seed)] = fut.result()
                    for off in [o for o in offline_waiting if o[1] == seed and spec.name == "online"]:
                        offline_waiting.remove(off)
                        running[pool.submit(_run_one, sc, off[0], seed, time_scale, ckpt, queue)] = off
    finally:
        stop.set()
        drawer.join(timeout=5)
        for bar in bars.values():
            bar.close()
        manager.shutdown()
    wall = time.perf_counter() - wall0
    return write_outputs(base, sc, specs, seed_list, results, out_dir, time_scale, wall, engine)


def write_outputs(base: Scenario, sc: Scenario, specs: list[MethodSpec], seeds: list[int],
                  results: dict[tuple[str, int], MethodResult], out_dir: Path, time_scale: float,
                  wall_s: float, engine: str = "inprocess") -> dict:
    phase_names = [p.name for p in sc.phases]
    rows = []
    for spec in specs:
        for seed in seeds:
            for r in results[(spec.name, seed)].records:
                rows.append({"method": spec.name, "seed": seed, "sim_time": r.sim_time, "vehicle": r.vehicle,
                             "task_id": r.task_id, "template": r.template, "demand_cycles": r.demand_cycles,
                             "data_bits": r.data_bits, "action": r.action, "latency_s": r.latency_s,
                             "phase": r.phase, "phase_name": phase_names[r.phase]})
    report.write_tasks_csv(out_dir / "tasks.csv", rows)
    tasks = report.read_tasks_csv(out_dir / "tasks.csv")
    names = [s.name for s in specs]
    labels = {s.name: s.label for s in specs}
    table = report.phase_table(tasks, names, phase_names)
    report.write_table(table, out_dir, labels, report.paper_table_i())
    report.plot_phase_means(table, out_dir / "phase_means.png", labels)
    events = {s.name: results[(s.name, seeds[0])].events for s in specs}
    traj = [n for n in names if n == "online" or n.startswith("dt-")] or names
    report.plot_trajectory(tasks, traj, out_dir / "trajectory.png", [p.start_s for p in sc.phases[1:]],
                           events, bin_s=max(sc.duration_s / 35, 1.0), labels=labels)
    meta = {
        "command": sys.argv,
        "scenario": base.name,
        "engine": engine,
        "time_scale": time_scale,
        "resolved_scenario": json.loads(sc.model_dump_json()),
        "methods": [{"name": s.name, "label": s.label, **{k: v for k, v in s.__dict__.items() if k != "name"}}
                    for s in specs],
        "seeds": seeds,
        "random_streams": {
            "derivation": "numpy SeedSequence([seed, stream, *key]) -> 63-bit seed (twinloop.engine.stream_seed)",
            "streams": {"sumo": STREAM_SUMO, "vehicle (local rate + tasks), key = vehicle number": STREAM_VEHICLE,
                        "agent (init, Boltzmann, replay), key = vehicle number": STREAM_AGENT,
                        "twin, key = trigger / scenario": STREAM_TWIN, "newcomer mentor": STREAM_MENTOR},
        },
        "versions": package_versions(),
        "platform": platform.platform(),
        "wall_s_total": wall_s,
        "runs": [{"method": m, "seed": s, "wall_s": r.wall_s, "tasks": len(r.records), "events": r.events,
                  "twin": r.twin} for (m, s), r in sorted(results.items())],
        "outputs": ["tasks.csv", "table.csv", "table.md", "phase_means.png", "trajectory.png", "checkpoints/"],
    }
    (out_dir / "run.json").write_text(json.dumps(meta, indent=1, default=_json_default))
    return meta


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(type(obj).__name__)
