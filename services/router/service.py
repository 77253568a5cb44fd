"""router: a Zenoh router as a Python session in router mode (what `twinloop up` embeds).

For machines that cannot pull the public eclipse/zenoh image: it takes zenohd's flags for what the stack
uses, so compose.yaml passes the same command to either image. Multicast scouting is always off
(it does not cross Docker networks); `--no-multicast-scouting` is accepted for zenohd compatibility.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
from pathlib import Path

from services.common import open_router, setup_logging

log = logging.getLogger("twinloop.router")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="router", description=__doc__)
    p.add_argument("-l", "--listen", action="append", default=None,
                   help="endpoint to listen on, repeatable (default tcp/0.0.0.0:7447)")
    p.add_argument("--no-multicast-scouting", action="store_true", help="accepted; scouting is always off")
    p.add_argument("--rest-http-port", choices=["none"], default="none",
                   help="accepted (zenohd's flag): this router has no REST plugin")
    p.add_argument("--log-level", default=os.environ.get("TWINLOOP_LOG", "INFO"))
    args = p.parse_args(argv)
    setup_logging(args.log_level, "router", os.environ.get("TWINLOOP_LOG_FORMAT", "text"))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    endpoints = args.listen or ["tcp/0.0.0.0:7447"]
    router = open_router(endpoints)
    ready = os.environ.get("TWINLOOP_READY_FILE")
    if ready:
        Path(ready).write_text(f"router {os.getpid()}\n")
    log.info("Zenoh router listening on %s", ", ".join(endpoints))
    stop.wait()
    router.close()
    if ready:
        Path(ready).unlink(missing_ok=True)
    return 0
