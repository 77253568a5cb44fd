"""The `twinloop` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from twinloop.scenario import ScenarioError


def _experiment(args: argparse.Namespace) -> int:
    from twinloop.experiment import run_experiment

    meta = run_experiment(args.scenario, args.methods, args.seeds, Path(args.out), args.time_scale,
                          args.first_seed, args.jobs, not args.no_progress)
    print(f"wrote {args.out}/tasks.csv, table.md, table.csv, phase_means.png, trajectory.png, run.json "
          f"({meta['wall_s_total']:.0f} s)")
    print((Path(args.out) / "table.md").read_text())
    return 0


def _bench(args: argparse.Namespace) -> int:
    from twinloop.bench import run_benchmarks

    run_benchmarks(args.names, repeats=args.repeats, time_scale=args.time_scale)
    return 0


def _scenario(args: argparse.Namespace) -> int:
    from twinloop.scenario import load_scenario, shipped_scenarios

    if not args.name:
        print("\n".join(shipped_scenarios()))
        return 0
    sc = load_scenario(args.name)
    print(sc.model_dump_json(indent=1) if args.show else f"{args.name}: valid ({len(sc.phases)} phases, "
          f"{sc.n_servers} servers, {sc.duration_s:g} s)")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="twinloop", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    ex = sub.add_parser("experiment", help="run methods x seeds in-process and write tables and figures")
    ex.add_argument("--scenario", default="reference", help="shipped name (paper, reference) or a YAML file")
    ex.add_argument("--methods", default="online,dt-k1", help="comma list or 'all' (the ten rows of Table I)")
    ex.add_argument("--seeds", type=int, default=1, help="number of seeds")
    ex.add_argument("--first-seed", type=int, default=1)
    ex.add_argument("--out", default="runs/latest")
    ex.add_argument("--time-scale", type=float, default=1.0, help="shrink every phase and T_DT by F (0 < F <= 1)")
    ex.add_argument("--jobs", type=int, default=2, help="runs in parallel (processes)")
    ex.add_argument("--no-progress", action="store_true")
    ex.set_defaults(fn=_experiment)

    be = sub.add_parser("bench", help="run benchmarks; prints one JSON object per line")
    be.add_argument("names", nargs="*", help="twin_whatif, grid_wall (default: all)")
    be.add_argument("--repeats", type=int)
    be.add_argument("--time-scale", type=float, help="grid_wall: estimate from a scaled grid")
    be.set_defaults(fn=_bench)

    scn = sub.add_parser("scenario", help="list shipped scenarios, or validate one")
    scn.add_argument("name", nargs="?")
    scn.add_argument("--show", action="store_true", help="print the resolved scenario")
    scn.set_defaults(fn=_scenario)

    args = parser.parse_args(argv)
    if getattr(args, "seeds", 1) < 1:
        parser.error("--seeds must be >= 1")
    try:
        return args.fn(args)
    except ScenarioError as exc:
        print(f"twinloop: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
