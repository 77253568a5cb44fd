"""`twinloop experiment`: methods x seeds on an engine, then tasks.csv, tables, figures, run.json.

The engine is looked up by name in the `twinloop.engines` registry (twinloop.plugins): `inprocess` (below) runs
each (method, seed) in this package; other layers register theirs (`services`: the whole Zenoh stack per run).
Each run goes to its own worker process (libsumo: one simulation per process; DT methods start one more
process for the twin), `jobs` at a time for a parallel engine, one at a time otherwise. Offline of seed s deploys
the agents of the Online run of seed s + 1 (twinloop.offline), so it starts once that run has finished; where the
seeds asked for do not include s + 1, that Online run is added as Offline's source and not reported. Every
Offline variant (twinloop.offline) is scheduled so; offline-warmup runs in-process only. `offline-from-<scenario>`'s
sources are Online runs on that scenario (`online@<scenario>`, never reported), their agents in checkpoints/<scenario>/.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import threading
import time
from pathlib import Path

import yaml

from twinloop import plugins, report
from twinloop.curves import write_run_curves
from twinloop.executors import (
    EXECUTORS,
    ExecutorError,
    Run,
    RunFailure,
    connect_ray,
    disconnect_ray,
    ray_queue,
    run_local,
    run_ray,
    write_atomically,
)
from twinloop.inprocess import MethodResult, run_method
from twinloop.manifest import RunEntry, manifest, method_entry
from twinloop.methods import MethodSpec, parse_methods
from twinloop.observation import observation_meaning
from twinloop.offline import online_checkpoint, source_seed
from twinloop.plugins import RunEngine, RunRequest
from twinloop.policies import DEFAULT_POLICY, load_policy
from twinloop.progress import Display, progress_display
from twinloop.records import RunRecords
from twinloop.scenario import Scenario, ScenarioError, load_scenario, with_overrides


def run_inprocess(req: RunRequest) -> MethodResult:
    import torch

    torch.set_num_threads(1)  # tiny per-agent matmuls: one thread per process is fastest on 2 cores
    return run_method(req.sc, req.spec, req.seed, req.time_scale, req.checkpoint_dir, req.progress,
                      req.warmup_agents)


INPROCESS = RunEngine(run_inprocess)  # registered as `inprocess` under twinloop.engines (pyproject.toml)


def check_warmup_source(sc: Scenario, engine: str, executor: str) -> None:
    """offline-warmup deploys the warm-up checkpoint of an Online run, which only the in-process engine writes,
    in this node's checkpoints/ (a Ray node passes on the final checkpoint alone)."""
    if engine != "inprocess" or executor != "local":
        raise ScenarioError(f"offline-warmup runs on --engine inprocess with --executor local only (here --engine "
                            f"{engine} --executor {executor}): only there does its source Online run leave the "
                            "agents of its warm-up where it reads them")
    if len(sc.phases) < 2:
        raise ScenarioError(f"offline-warmup needs a phase after the warm-up: scenario {sc.name!r} has one phase")


def source_worlds(sc: Scenario, specs: list[MethodSpec], time_scale: float) -> dict[str, Scenario]:
    """The scenario of each `offline-from-<name>` source, scaled as the grid: its agents must fit this grid's world
    (the policy's signature: observation and action sizes, architecture) and read its observations alike
    (`observation_meaning`: normalisers, feature order), or the variant is refused here."""
    worlds = {}
    for spec in specs:
        if not spec.trained_on or spec.trained_on in worlds:
            continue
        if spec.trained_on == sc.name:
            raise ScenarioError(f"{spec.name}: the run's own scenario is `offline` (its agents of another seed)")
        world = load_scenario(spec.trained_on).scaled(time_scale)
        policy = load_policy(spec.policy)
        if policy.signature(world) != policy.signature(sc):
            raise ScenarioError(f"{spec.name}: a {spec.policy} agent of scenario {spec.trained_on!r} does not fit "
                                f"{sc.name!r} ({policy.signature(world)} against {policy.signature(sc)})")
        theirs, ours = observation_meaning(world.agent), observation_meaning(sc.agent)
        if differ := {k: (theirs[k], ours[k]) for k in ours if theirs[k] != ours[k]}:
            raise ScenarioError(f"{spec.name}: the agents of scenario {spec.trained_on!r} read their observations "
                                f"otherwise ({', '.join(f'agent.{k}: {a!r} against {b!r}' for k, (a, b) in differ.items())})")
        worlds[spec.trained_on] = world
    return worlds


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
    overrides: dict[str, object] | None = None,
    executor: str = "local",
    ray_address: str | None = None,
    policy: str = DEFAULT_POLICY,
) -> dict:
    """Run the grid and write its outputs; a run that fails is reported in run.json (`failed_runs`) while the
    others finish (the tables then hold the runs that did)."""
    if executor not in EXECUTORS:
        raise ExecutorError(f"unknown executor {executor!r} (known: {', '.join(EXECUTORS)})")
    runner = plugins.load_engine(engine)  # an unknown engine fails before anything is written
    base = load_scenario(scenario)
    if overrides:  # every run (and every process of a services run) loads the same file
        base = with_overrides(base, overrides)
    sc = base.scaled(time_scale)
    specs = parse_methods(methods, policy)  # an unknown method or policy fails before anything is written
    if any(s.offline == "warmup" for s in specs):
        check_warmup_source(sc, engine, executor)
    online = parse_methods("online", policy)[0]
    if any(s.offline and not s.trained_on for s in specs) and not any(s.name == "online" for s in specs):
        specs = [online, *specs]  # offline deploys the converged Online weights
    worlds = source_worlds(sc, specs, time_scale)  # a source scenario that cannot serve fails here
    seed_list = list(range(first_seed, first_seed + seeds))
    out_dir = out_dir.resolve()  # the runs may execute in other working directories (Ray workers)
    if executor == "ray":
        connect_ray(ray_address)  # a cluster that cannot be reached fails before anything is written
    out_dir.mkdir(parents=True, exist_ok=True)
    if overrides:
        scenario = str(out_dir / "scenario.yaml")
        Path(scenario).write_text(yaml.safe_dump(base.model_dump(mode="json"), sort_keys=False))
    ckpt = out_dir / "checkpoints"
    ckpt.mkdir(exist_ok=True)

    warmup = any(s.offline == "warmup" for s in specs)  # ~80 MB a run: only when a variant deploys them

    def request(spec: MethodSpec, seed: int) -> RunRequest:
        if spec.is_online and spec.trained_on:  # an offline-from-<name>'s source: on its own world
            return RunRequest(spec.trained_on, worlds[spec.trained_on], spec, seed, time_scale,
                              ckpt / spec.trained_on, out_dir / engine)
        return RunRequest(scenario, sc, spec, seed, time_scale, ckpt / spec.trained_on, out_dir / engine,
                          warmup_agents=warmup)

    offline = [(s, seed) for seed in seed_list for s in specs if s.offline]
    sources = {(s.source(), source_seed(seed)) for s, seed in offline}  # (its Online spec, the seed it deploys)
    grid = [(s, seed) for seed in seed_list for s in specs if not s.offline]
    grid += sorted(sources - set(grid), key=lambda j: (j[0].name, j[1]))
    grid.sort(key=lambda j: (not j[0].is_online, j[1]))  # Online first: Offline waits for it
    runs = [Run(request(spec, seed), keep_checkpoint=(spec, seed) in sources) for spec, seed in grid]
    runs += [Run(request(spec, seed), after=(spec.source().name, source_seed(seed))) for spec, seed in offline]

    ctx = mp.get_context("spawn")
    manager = ctx.Manager() if executor == "local" else None
    queue = manager.Queue() if manager is not None else ray_queue()
    bars: dict[str, Display] = {}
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
                bars[key] = progress_display(round(sc.duration_s), f"{key:<18}", len(bars))
            bars[key].update(round(t) - bars[key].n)

    def keep_checkpoint(run: Run, data: bytes) -> None:
        # the worker may have run on another node (its file is not here); on this node it is the same bytes
        write_atomically(online_checkpoint(ckpt, run.request.seed), data)

    drawer = threading.Thread(target=draw, daemon=True)
    drawer.start()
    wall0 = time.perf_counter()
    try:
        outcome = (run_local(runner, runs, queue, jobs) if executor == "local"
                   else run_ray(runner, runs, queue, keep_checkpoint))
    finally:
        stop.set()
        drawer.join(timeout=5)
        for bar in bars.values():
            bar.close()
        if manager is not None:
            manager.shutdown()
        else:
            disconnect_ray()
    wall = time.perf_counter() - wall0
    return write_outputs(base, sc, specs, seed_list, outcome.results, out_dir, time_scale, wall, engine,
                         overrides or {}, executor, outcome.failures)


def write_outputs(base: Scenario, sc: Scenario, specs: list[MethodSpec], seeds: list[int],
                  results: dict[tuple[str, int], MethodResult], out_dir: Path, time_scale: float,
                  wall_s: float, engine: str = "inprocess", overrides: dict | None = None, executor: str = "local",
                  failures: dict[tuple[str, int], RunFailure] | None = None) -> dict:
    runs = [RunRecords(spec.name, seed, results[(spec.name, seed)].records, results[(spec.name, seed)].events)
            for spec in specs for seed in seeds if (spec.name, seed) in results]
    curve_outputs = write_run_curves(out_dir, {key: r.curves for key, r in results.items() if r.curves})
    phase_names, phase_starts = [p.name for p in sc.phases], [p.start_s for p in sc.phases]
    reported = {spec.name for spec in specs}  # not a source run on another scenario

    def learning(r: MethodResult) -> dict:
        return r.curves["physical"].summary(phase_starts, phase_names) if "physical" in r.curves else {}

    meta = manifest(
        scenario=base.name, engine=engine, executor=executor,
        failed_runs=[{"method": m, "seed": s, "error": f.error, "traceback": f.traceback}
                     for (m, s), f in sorted((failures or {}).items())],
        time_scale=time_scale, overrides=overrides or {}, resolved_scenario=json.loads(sc.model_dump_json()),
        methods=[method_entry(s) for s in specs],
        seeds=seeds,
        offline_sources={str(seed): source_seed(seed) for seed in seeds} if any(s.offline for s in specs) else {},
        wall_s_total=wall_s,
        runs=[RunEntry(method=m, seed=s, wall_s=r.wall_s, tasks=len(r.records), events=r.events, twin=r.twin,
                       learning=learning(r),
                       **({} if s in seeds and m in reported else {"reported": False, "why": "an Offline run's source"}))
              for (m, s), r in sorted(results.items())],
        outputs=[*report.OUTPUTS, "checkpoints/", *curve_outputs],
    ).model_dump(mode="json")
    report.write_run_outputs(out_dir, [p.name for p in sc.phases], [p.start_s for p in sc.phases[1:]], sc.duration_s,
                             runs, {s.name: s.label for s in specs}, meta, report.paper_table_i())
    return meta
