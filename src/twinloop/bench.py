"""`twinloop bench`: performance figures as JSON lines (one object per benchmark, with its `name`).

Benchmarks measure, they do not assert: targets are printed next to the figures. They come from the
`twinloop.benchmarks` registry (twinloop.plugins): the core's own are here, those that start services are
registered by the services package (services/bench.py).
"""

from __future__ import annotations

import inspect
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from twinloop import plugins
from twinloop.engine import Engine, Snapshot
from twinloop.manifest import source_commit
from twinloop.scenario import load_scenario
from twinloop.twin import train_in_twin


def physical_snapshot(scenario: str = "reference", at_s: float = 525.5, seed: int = 1) -> Snapshot:
    """Phi of an Online run at the paper's first phase-1 trigger (65 agents with real replay buffers)."""
    sc = load_scenario(scenario)
    engine = Engine(sc, seed)
    snaps: list[Snapshot] = []
    engine.before_tasks.append(lambda e: snaps.append(e.snapshot()) if e.t >= at_s and not snaps else None)
    try:
        engine.run_until(at_s)
    finally:
        engine.close()
    return snaps[0]


def bench_twin_whatif(repeats: int = 3, t_dt_s: float = 500.0, threads: tuple[int, ...] = (1, 2)) -> dict:
    """T_DT simulated seconds of what-if training with 65 agents, learning included."""
    sc = load_scenario("reference")
    snap = physical_snapshot()
    out: dict = {"name": "twin_whatif", "t_dt_s": t_dt_s, "agents": len(snap.agents), "repeats": repeats,
                 "target_sim_s_per_wall_s": 200.0}
    for n in threads:
        torch.set_num_threads(n)
        walls, tasks = [], 0
        for r in range(repeats):
            t0 = time.perf_counter()
            res = train_in_twin(sc, snap, seed=100 + r, multi=False, t_dt_s=t_dt_s)
            walls.append(time.perf_counter() - t0)
            tasks = res.scenarios[0].tasks
        med = statistics.median(walls)
        out[f"threads{n}"] = {"wall_s_median": round(med, 3), "wall_s_all": [round(w, 3) for w in walls],
                              "sim_s_per_wall_s": round(t_dt_s / med, 1), "tasks": tasks,
                              "ms_per_task": round(1e3 * med / max(tasks, 1), 3)}
    torch.set_num_threads(1)
    return out


def bench_whatif_reality(time_scale: float = 1.0, sizes: tuple[int, ...] = (65, 250), seeds: int = 5,
                         at_s: float = 600.0, horizon_s: float = 200.0) -> dict:
    """What-if answers against reality (twinloop.whatif.reality_check) on the reference scenario: "RSUs 3 and 7
    fail now" asked 100 s into phase 1 of an Online run (65 vehicles), then made to happen in a second run of the
    seed; per seed the predicted and realised mean latency over the horizon. Then the what-if's wall time from the
    first seed's Phi for each fleet size in `sizes` (Phi's 65, and that many vehicles by a `vehicles` change)."""
    from twinloop.inprocess import run_method
    from twinloop.methods import parse_method
    from twinloop.whatif import WhatIf, reality_check, what_if

    sc = load_scenario("reference").scaled(time_scale)
    at, horizon = at_s * time_scale, horizon_s * time_scale
    checks = [reality_check(sc, "online", seed, at, [3, 7], horizon, time_scale) for seed in range(1, seeds + 1)]
    ratios = [c.predicted.mean / c.realised.mean for c in checks]
    snap = run_method(sc, parse_method("online"), 1, time_scale, snapshot_at_s=at).snapshot
    walls = {}
    for n in sizes:
        answer = what_if(sc, snap, WhatIf(rsus_out=[3, 7], vehicles=n - len(snap.vehicles), horizon_s=horizon), 1)
        walls[str(n)] = {"wall_s": round(answer.wall_s, 2), "tasks": answer.current.tasks}
    return {"name": "whatif_reality", "time_scale": time_scale, "at_s": at, "horizon_s": horizon, "rsus_out": [3, 7],
            "per_seed": [{"seed": c.seed, "predicted_mean_s": round(c.predicted.mean, 3),
                          "realised_mean_s": round(c.realised.mean, 3), "relative_error": round(c.relative_error, 3),
                          "tasks": c.realised.tasks} for c in checks],
            "geometric_mean_ratio": round(float(np.exp(np.mean(np.log(ratios)))), 3),
            "whatif_wall_by_vehicles": walls}


def bench_grid_wall(time_scale: float = 1.0, jobs: int = 2) -> dict:
    """Wall time of all ten methods, one seed, in-process; scaled runs are an estimate (wall / time_scale)."""
    from twinloop.experiment import run_experiment

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        meta = run_experiment("reference", "all", 1, Path(tmp), time_scale=time_scale, jobs=jobs,
                              show_progress=False)
        wall = time.perf_counter() - t0
    return {"name": "grid_wall", "time_scale": time_scale, "jobs": jobs, "wall_s": round(wall, 1),
            "estimated_full_wall_s": round(wall / time_scale, 1), "measured": time_scale == 1.0,
            "per_method_wall_s": {r["method"]: round(r["wall_s"], 1) for r in meta["runs"]},
            "target_wall_s": 240.0}


TOUCH_PASS = """
import sys, time
import numpy as np
chunk = int(float(sys.argv[2]) * 1e6)
held, times = [], []
for _ in range(int(float(sys.argv[1]) * 1e9 / chunk)):
    t = time.perf_counter()
    block = np.empty(chunk, dtype=np.uint8)
    block[::4096] = 1  # one write per page: the first touch is what is timed
    held.append(block)
    times.append(time.perf_counter() - t)
print(" ".join(map(repr, times)))
"""


def bench_first_touch(gb: float = 6.0, chunk_mb: float = 1.83, passes: int = 2) -> dict:
    """What touching memory costs the first time, in a fresh process per pass: `gb` GB in agent-blob-sized chunks
    (1.83 MB), all held, as a snapshot of 1000 agents holds them. On a VM whose memory the host backs on first use
    (this project's 2-core machines), guest memory no process has used yet costs ~10x more than memory used
    before, so a pass slows down once it runs past what earlier processes touched; the next pass is fast there."""
    import subprocess
    import sys

    runs = []
    for _ in range(passes):
        out = subprocess.run([sys.executable, "-c", TOUCH_PASS, str(gb), str(chunk_mb)], check=True,
                             capture_output=True, text=True, timeout=600).stdout
        times = [float(x) for x in out.split()]
        q = max(1, len(times) // 4)
        runs.append({"ms_per_GB_by_quarter": [round(1e3 * statistics.median(times[k:k + q]) * 1e3 / chunk_mb, 1)
                                              for k in range(0, 4 * q, q)], "wall_s": round(sum(times), 2)})
    return {"name": "first_touch", "gb": gb, "chunk_mb": chunk_mb, "passes": runs}


def machine() -> dict[str, str]:
    """What a timing depends on most: the CPU's model (machines of one kind differ: Intel with AMX, AMD Zen 4) and
    the instruction set torch's CPU kernels use on it."""
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), "") if Path("/proc/cpuinfo").is_file() else ""
    return {"cpu_model": model or platform.processor() or platform.machine(),
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability()}


def run_benchmarks(names: list[str], **kwargs) -> list[dict]:
    """Run the benchmarks named (all for none), printing each result as it comes, each with the `machine` it
    ran on; a keyword goes to those benchmarks that take it, None means each one's default."""
    results = []
    where = machine()
    for fn in plugins.load_benchmarks(names).values():
        params = inspect.signature(fn).parameters
        res = {**fn(**{k: v for k, v in kwargs.items() if v is not None and k in params}), "machine": where}
        print(json.dumps(res), flush=True)
        results.append(res)
    return results


# ---- baselines ------------------------------------------------------------------------------------
def save_results(path: Path, results: list[dict]) -> None:
    """Results with where they were measured (date, commit, machine): the baseline for a later --compare."""
    commit = source_commit()
    meta = {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "commit": commit, "platform": platform.platform(),
            "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(), **machine()}
    Path(path).write_text(json.dumps({"measured": meta, "results": results}, indent=1))


def numeric_figures(result: dict, prefix: str = "") -> dict[str, float]:
    """Every number in a result, by its dotted path (lists of results are keyed by position)."""
    out: dict[str, float] = {}
    items = result.items() if isinstance(result, dict) else enumerate(result)
    for key, value in items:
        path = f"{prefix}{key}"
        if isinstance(value, bool):
            continue
        if isinstance(value, int | float):
            out[path] = float(value)
        elif isinstance(value, dict | list):
            out.update(numeric_figures(value, f"{path}."))
    return out


def compare(results: list[dict], baseline_path: Path) -> list[dict]:
    """Each figure of `results` next to the same figure of a saved baseline, as now / baseline."""
    saved = json.loads(Path(baseline_path).read_text())
    before = {r["name"]: numeric_figures(r) for r in saved["results"]}
    rows = []
    for r in results:
        old = before.get(r["name"], {})
        for key, now in numeric_figures(r).items():
            if key in old:
                ratio = now / old[key] if old[key] else None
                rows.append({"name": r["name"], "figure": key, "baseline": old[key], "now": now,
                             "ratio": None if ratio is None else round(ratio, 3)})
    return rows


def other_machine(baseline_path: Path) -> str | None:
    """Why a saved baseline's ratios compare two machines (its CPU model or torch's CPU capability is not this
    one's), or None where it was measured on this kind of CPU."""
    measured = json.loads(Path(baseline_path).read_text()).get("measured", {})
    here = machine()
    differ = [f"{k} {measured.get(k, 'unrecorded')!r} there, {v!r} here" for k, v in here.items() if measured.get(k) != v]
    return "; ".join(differ) or None


def print_comparison(rows: list[dict], baseline_path: Path) -> None:
    if why := other_machine(baseline_path):
        warning = f"# WARNING: the baseline was measured on another CPU ({why}): these ratios compare two machines"
        print(warning, file=sys.stderr)
        print(warning)
    print(f"# against {baseline_path} (ratio = now / baseline)")
    for row in rows:
        ratio = "-" if row["ratio"] is None else f"{row['ratio']:.3f}"
        print(f"{row['name']:<16} {row['figure']:<44} {row['baseline']:>12.4g} {row['now']:>12.4g} {ratio:>8}")
