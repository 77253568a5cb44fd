"""The `twinloop` command line.

Its subcommands come from the `twinloop.commands` registry (twinloop.plugins): the core registers experiment,
bench, scenario, keep, report and whatif (below), the services package registers `up` and `view`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

from twinloop import plugins
from twinloop.errors import InputError
from twinloop.executors import EXECUTORS
from twinloop.policies import DEFAULT_POLICY, policy_names
from twinloop.scenario import ScenarioError


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, not {value}")
    return value


def _override(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"not KEY=VALUE: {text!r}")
    try:
        return key.strip(), yaml.safe_load(value)
    except yaml.YAMLError as exc:
        raise argparse.ArgumentTypeError(f"{key}: not a YAML value: {value!r} ({exc})") from None


def _experiment(args: argparse.Namespace) -> int:
    from twinloop.experiment import run_experiment

    meta = run_experiment(args.scenario, args.methods, args.seeds, Path(args.out), args.time_scale,
                          args.first_seed, args.jobs, not args.no_progress, args.engine, dict(args.set),
                          args.executor, args.ray_address, args.policy)
    print(f"wrote {args.out}/tasks.csv, table.md, table.csv, phase_means.png, trajectory.png, run.json "
          f"({meta['wall_s_total']:.0f} s)")
    print((Path(args.out) / "table.md").read_text())
    for failed in meta["failed_runs"]:
        print(f"FAILED {failed['method']} seed {failed['seed']}: {failed['error']}", file=sys.stderr)
    return 1 if meta["failed_runs"] else 0


def add_experiment(sub: argparse._SubParsersAction) -> None:
    ex = sub.add_parser("experiment", help="run methods x seeds on an engine and write tables and figures")
    ex.add_argument("--scenario", default="reference", help="shipped name (paper, reference) or a YAML file")
    ex.add_argument("--methods", default="online,dt-k1",
                    help="comma list, 'all' (the ten rows of Table I) or 'baselines' (greedy-oracle, least-loaded, "
                         "nearest-rsu, local-only)")
    ex.add_argument("--policy", default=DEFAULT_POLICY,
                    help="the registered policy (entry point group twinloop.policies) every learning row learns "
                         f"with: {', '.join(policy_names())}")
    ex.add_argument("--seeds", type=_positive_int, default=1, help="number of seeds")
    ex.add_argument("--first-seed", type=int, default=1)
    ex.add_argument("--out", default="runs/latest")
    ex.add_argument("--time-scale", type=float, default=1.0, help="shrink every phase and T_DT by F (0 < F <= 1)")
    ex.add_argument("--jobs", type=int, default=2, help="runs in parallel (processes; one at a time for services)")
    ex.add_argument("--no-progress", action="store_true")
    ex.add_argument("--set", action="append", type=_override, default=[], metavar="KEY=VALUE",
                    help="override a scenario value by its dotted key (YAML value), e.g. twin.sync_carries=weights")
    ex.add_argument("--engine", choices=plugins.engine_names(), default="inprocess",
                    help="inprocess: one process per run; services: the whole Zenoh stack per run (lockstep)")
    ex.add_argument("--executor", choices=EXECUTORS, default="local",
                    help="local: a process pool here; ray: each run a task on a Ray cluster (pip install "
                         "'twinloop[ray]'; Offline runs wait for their Online run's result)")
    ex.add_argument("--ray-address", metavar="HOST:PORT",
                    help="the Ray cluster's head (as `ray start --head` prints); default: start one here")
    ex.set_defaults(fn=_experiment)


def _bench(args: argparse.Namespace) -> int:
    from twinloop.bench import compare, print_comparison, run_benchmarks, save_results

    if args.compare and not Path(args.compare).is_file():
        raise ScenarioError(f"--compare: no baseline file {args.compare}")
    results = run_benchmarks(args.names, repeats=args.repeats, time_scale=args.time_scale, sizes=args.sizes,
                             steady_s=args.steady_s, gb=args.gb, wall_s=args.wall_s)
    if args.save:
        save_results(Path(args.save), results)
    if args.compare:
        print_comparison(compare(results, Path(args.compare)), Path(args.compare))
    return 0


def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of fleet sizes: {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError("fleet sizes are positive integers")
    return sizes


def add_bench(sub: argparse._SubParsersAction) -> None:
    be = sub.add_parser("bench", help="run benchmarks; prints one JSON object per line")
    be.add_argument("names", nargs="*", help=f"{', '.join(plugins.benchmark_names())} (default: all)")
    be.add_argument("--repeats", type=int)
    be.add_argument("--time-scale", type=float, help="grid_wall: estimate from a scaled grid")
    be.add_argument("--sizes", type=_sizes, metavar="N,N", help="fleet_realtime, twin_cycle, soak, dashboard: fleet sizes")
    be.add_argument("--wall-s", type=float, metavar="S", help="soak, dashboard: wall seconds a run lasts (realtime at 1x)")
    be.add_argument("--steady-s", type=float, metavar="S",
                    help="fleet_realtime: run until every agent learns, then S more simulated seconds")
    be.add_argument("--gb", type=float, help="first_touch: GB each pass touches")
    be.add_argument("--save", metavar="FILE", help="write the results, with date, commit and machine, as a baseline")
    be.add_argument("--compare", metavar="FILE", help="print every figure against a saved baseline, as a ratio")
    be.set_defaults(fn=_bench)


def _scenario(args: argparse.Namespace) -> int:
    from twinloop.scenario import load_scenario, shipped_scenarios

    if not args.name:
        print("\n".join(shipped_scenarios()))
        return 0
    sc = load_scenario(args.name)
    print(sc.model_dump_json(indent=1) if args.show else f"{args.name}: valid ({len(sc.phases)} phases, "
          f"{sc.n_servers} servers, {sc.duration_s:g} s)")
    return 0


def add_scenario(sub: argparse._SubParsersAction) -> None:
    scn = sub.add_parser("scenario", help="list shipped scenarios, or validate one")
    scn.add_argument("name", nargs="?")
    scn.add_argument("--show", action="store_true", help="print the resolved scenario")
    scn.set_defaults(fn=_scenario)


def _keep(args: argparse.Namespace) -> int:
    from twinloop.results import keep

    kept = keep([Path(d) for d in args.run_dirs], Path(args.dest), add=args.add,
                against=Path(args.against) if args.against else None)
    print(f"kept {len(kept['kept']['runs'])} runs (seeds {kept['seeds']}) in {args.dest}")
    return 0


def add_keep(sub: argparse._SubParsersAction) -> None:
    kp = sub.add_parser("keep", help="pack finished experiments of one grid (tasks, metadata) into a results/ folder")
    kp.add_argument("run_dirs", nargs="+", metavar="RUN_DIR",
                    help="experiments' --out folders (tasks.csv, run.json): the same grid, other seeds")
    kp.add_argument("dest", help="e.g. results/reference-inprocess")
    kp.add_argument("--add", action="store_true", help="DEST already keeps seeds of this grid: add these to them")
    kp.add_argument("--against", metavar="FOLDER",
                    help="a kept grid (same scenario, engine, time scale) the report pairs these runs with, seed by "
                         "seed: an ablation's or an extra method's baseline, e.g. results/reference-inprocess")
    kp.set_defaults(fn=_keep)


def _report(args: argparse.Namespace) -> int:
    from twinloop.results import write_results_md

    written = write_results_md(Path(args.root), Path(args.out), Path(args.reference_data) if args.reference_data else None)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def add_report(sub: argparse._SubParsersAction) -> None:
    rp = sub.add_parser("report", help="regenerate docs/RESULTS.md and its figures from the kept results alone")
    rp.add_argument("root", nargs="?", default="results", help="the folder of kept experiments (default: results)")
    rp.add_argument("--out", default="docs/RESULTS.md")
    rp.add_argument("--reference-data", metavar="DIR",
                    help="the reference's result files (online.csv, 1_500.csv), drawn next to ours where present")
    rp.set_defaults(fn=_report)


def _rsu_list(text: str) -> list[int]:
    try:
        return [int(j) for j in text.split(",") if j.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma list of RSU indices: {text!r}") from None


def _rsu_rate(text: str) -> tuple[int, float]:
    rsu, sep, rate = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return int(rsu), float(rate)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not RSU=HZ: {text!r}") from None


def _whatif(args: argparse.Namespace) -> int:
    import json

    from twinloop.whatif import ask_run

    answer = ask_run(Path(args.run_dir), args.method, args.seed, args.at, {
        "rsus_out": args.rsus_out, "rsu_rate_hz": dict(args.rsu_rate), "vehicles": args.vehicles,
        "cycles": args.cycles, "data": args.data, "horizon_s": args.horizon, "retrain": args.retrain})
    rows = [("current agents", answer.current), *([("retrained", answer.retrained)] if answer.retrained else [])]
    print(f"what if, at t = {answer.at_s:g} s of {args.method} seed {args.seed}, over {args.horizon:g} s "
          f"({answer.wall_s:.1f} s to answer):")
    for name, o in rows:
        print(f"  {name:<15} {o.tasks:>6} tasks  mean {o.mean:8.2f} s  P90 {o.p90:8.2f} s  P99 {o.p99:8.2f} s")
    if args.out:
        Path(args.out).write_text(json.dumps(answer.record(), indent=1))
        print(f"wrote {args.out}")
    return 0


def add_whatif(sub: argparse._SubParsersAction) -> None:
    wi = sub.add_parser("whatif", help="ask the twin what if something changed at a time of a finished run")
    wi.add_argument("run_dir", metavar="RUN_DIR", help="a finished `twinloop experiment --out` folder (run.json)")
    wi.add_argument("--method", required=True, help="one of the run's methods")
    wi.add_argument("--seed", type=int, required=True, help="one of the run's seeds")
    wi.add_argument("--at", type=float, required=True, metavar="S",
                    help="simulated seconds into the run: the run is replayed to there (it is seeded) and Phi taken")
    wi.add_argument("--horizon", type=float, required=True, metavar="S", help="simulated seconds to look ahead")
    wi.add_argument("--rsus-out", type=_rsu_list, default=[], metavar="J,J", help="RSUs out of service")
    wi.add_argument("--rsu-rate", type=_rsu_rate, action="append", default=[], metavar="J=HZ",
                    help="an RSU at another service rate (repeatable)")
    wi.add_argument("--vehicles", type=int, default=0, metavar="N", help="vehicles more (negative: fewer)")
    wi.add_argument("--cycles", type=float, default=1.0, metavar="F", help="each task's CPU cycles, times F")
    wi.add_argument("--data", type=float, default=1.0, metavar="F", help="each task's input size, times F")
    wi.add_argument("--retrain", action="store_true", help="also answer for agents retrained in the changed world")
    wi.add_argument("--out", metavar="FILE", help="write the whole answer as JSON (with each RSU's load over time)")
    wi.set_defaults(fn=_whatif)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="twinloop", description="The TwinLoop command line.")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in plugins.commands().values():
        add(sub)
    args = parser.parse_args(argv)
    try:
        return args.fn(args)
    except (ScenarioError, plugins.PluginError, InputError) as exc:
        print(f"twinloop: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
