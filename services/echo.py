"""echo: the process `twinloop bench zenoh_floor` measures against. It serves bench/echo/<i> the way the RSUs
serve their keys (a Service, an inline handler) and does no work: it answers with its query's payload.

    python -m services.echo --index 3 --connect tcp/127.0.0.1:7447 --deployment floor-1
"""

from __future__ import annotations

import argparse

from services.common import Service, add_common_args, query_payload, run_main, setup_logging


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="echo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--index", type=int, required=True)
    add_common_args(p)
    args = p.parse_args(argv)
    setup_logging(args.log_level, f"echo{args.index}", args.log_format)
    svc = Service(f"echo{args.index}", args.connect, args.deployment)
    svc.install_signal_handlers()
    svc.serve(svc.keys.bench_echo(args.index), query_payload, inline=True)
    svc.token(svc.keys.alive("echo", str(args.index)))
    svc.stop.wait()
    svc.close()
    return 0


if __name__ == "__main__":
    run_main(main)
