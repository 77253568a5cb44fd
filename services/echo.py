"""echo: the process `twinloop bench zenoh_floor` measures against. It serves bench/echo/<i> the way the RSUs
serve their keys (a Service, an inline handler) and does no work: it answers with its query's payload.

    python -m services.echo --index 3 --zenoh tcp/127.0.0.1:7447 --deployment floor-1
"""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field

from services.common import Service, query_payload, run_main, setup_logging
from services.settings import ServiceSettings


class EchoSettings(ServiceSettings):
    prog: ClassVar[str] = "echo"

    index: int = Field(ge=0)
    """which echo process: it serves bench/echo/<index>"""


def main(argv: list[str] | None = None) -> int:
    args = EchoSettings.parse(argv)
    setup_logging(args.log, f"echo{args.index}", args.log_format)
    svc = Service.of(f"echo{args.index}", args)
    svc.install_signal_handlers()
    svc.serve(svc.keys.bench_echo(args.index), query_payload, inline=True)
    svc.token(svc.keys.alive("echo", str(args.index)))
    svc.stop.wait()
    svc.close()
    return 0


if __name__ == "__main__":
    run_main(main)
