"""The `twinloop` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from twinloop.scenario import ScenarioError


def _experiment(args: argparse.Namespace) -> int:
    from twinloop.experiment import run_experiment

    meta = run_experiment(args.scenario, args.methods, args.seeds, Path(args.out), args.time_scale,
                          args.first_seed, args.jobs, not args.no_progress, args.engine)
    print(f"wrote {args.out}/tasks.csv, table.md, table.csv, phase_means.png, trajectory.png, run.json "
          f"({meta['wall_s_total']:.0f} s)")
    print((Path(args.out) / "table.md").read_text())
    return 0


def _bench(args: argparse.Namespace) -> int:
    from twinloop.bench import run_benchmarks

    run_benchmarks(args.names, repeats=args.repeats, time_scale=args.time_scale)
    return 0


def _up(args: argparse.Namespace) -> int:
    import signal
    import time

    from services.launcher import Stack, StackConfig

    cfg = StackConfig(scenario=args.scenario, time_scale=args.time_scale, seed=args.seed, clock=args.clock,
                      speed=args.speed, vehicle_hosts=args.vehicle_hosts, host_capacity=args.host_capacity,
                      zenoh_port=args.zenoh_port, port=args.port, deployment=args.deployment,
                      orchestrator_mode=args.mode, k=args.k, out_dir=args.out, log_dir=args.log_dir)
    stack = Stack(cfg)
    stopping = {"now": False}

    def on_signal(signum, frame):  # noqa: ARG001
        stopping["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    stack.start()
    print(f"TwinLoop is up: REST http://127.0.0.1:{args.port} (docs at /docs), Zenoh {stack.endpoint}, "
          f"deployment {args.deployment}, {stack.n_hosts} vehicle host(s), clock {args.clock}", flush=True)
    try:
        while not stopping["now"]:
            dead = [n for n, ok in stack.alive().items() if not ok]
            if dead:
                print(f"process(es) exited: {', '.join(dead)}; stopping", file=sys.stderr)
                break
            time.sleep(0.5)
    finally:
        stack.stop()
        print("stopped; no process left", flush=True)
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

    ex = sub.add_parser("experiment", help="run methods x seeds (in-process or over the services) and write tables and figures")
    ex.add_argument("--scenario", default="reference", help="shipped name (paper, reference) or a YAML file")
    ex.add_argument("--methods", default="online,dt-k1", help="comma list or 'all' (the ten rows of Table I)")
    ex.add_argument("--seeds", type=int, default=1, help="number of seeds")
    ex.add_argument("--first-seed", type=int, default=1)
    ex.add_argument("--out", default="runs/latest")
    ex.add_argument("--time-scale", type=float, default=1.0, help="shrink every phase and T_DT by F (0 < F <= 1)")
    ex.add_argument("--jobs", type=int, default=2, help="runs in parallel (processes)")
    ex.add_argument("--no-progress", action="store_true")
    ex.add_argument("--engine", choices=["inprocess", "services"], default="inprocess",
                    help="inprocess: one process per run; services: the whole Zenoh stack per run (lockstep)")
    ex.set_defaults(fn=_experiment)

    be = sub.add_parser("bench", help="run benchmarks; prints one JSON object per line")
    be.add_argument("names", nargs="*", help="twin_whatif, grid_wall, decision_rtt, zenoh_floor, snapshot_sync, services_ratio, "
                    "fleet_realtime, compose (default: all)")
    be.add_argument("--repeats", type=int)
    be.add_argument("--time-scale", type=float, help="grid_wall: estimate from a scaled grid")
    be.set_defaults(fn=_bench)

    up = sub.add_parser("up", help="run the whole stack as local processes (Ctrl-C stops everything)")
    up.add_argument("--scenario", default="reference")
    up.add_argument("--time-scale", type=float, default=1.0)
    up.add_argument("--seed", type=int, default=1)
    up.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    up.add_argument("--speed", type=float, default=1.0, help="realtime: simulated seconds per wall second")
    up.add_argument("--vehicle-hosts", type=int, default=2)
    up.add_argument("--host-capacity", type=int, default=0,
                    help="vehicles per host (0: no limit); with C > 0, enough hosts for the largest fleet start")
    up.add_argument("--mode", choices=["scheduled", "detect", "manual"], default="manual")
    up.add_argument("--k", type=int, default=None, help="scheduled mode: triggers per phase")
    up.add_argument("--port", type=int, default=8080, help="REST port of the orchestrator")
    up.add_argument("--zenoh-port", type=int, default=7447)
    up.add_argument("--deployment", default="default")
    up.add_argument("--out", default=None, help="the orchestrator writes tasks.csv and events.json here at the end")
    up.add_argument("--log-dir", default=None, help="one log file per process")
    up.set_defaults(fn=_up)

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
