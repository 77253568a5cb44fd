"""router: a Zenoh router as a Python session in router mode (what `twinloop up` embeds).

For machines that cannot pull the public eclipse/zenoh image: it takes zenohd's flags for what the stack
uses, so compose.yaml passes the same command to either image: `-c FILE` (a whole router configuration, the
users and access rules `make secrets` writes among them), or `-l ENDPOINT`, and `-e ENDPOINT` to link to another
site's router (it retries until that router answers, and again whenever the link is lost). Multicast scouting is always off
(it does not cross Docker networks); `--no-multicast-scouting` is accepted for zenohd compatibility.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import threading
from pathlib import Path

import zenoh

from services.common import init_zenoh_log, open_router, setup_logging

log = logging.getLogger("twinloop.router")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="router", description=__doc__)
    p.add_argument("-c", "--config", default=None, help="a router configuration file (JSON5), as zenohd's -c")
    p.add_argument("-l", "--listen", action="append", default=None,
                   help="endpoint to listen on, repeatable (default tcp/0.0.0.0:7447; with -c: the file's)")
    p.add_argument("-e", "--connect", action="append", default=None,
                   help="another router to link to, repeatable (as zenohd's -e); with -c its credentials are the file's")
    p.add_argument("--no-multicast-scouting", action="store_true", help="accepted; scouting is always off")
    p.add_argument("--rest-http-port", choices=["none"], default="none",
                   help="accepted (zenohd's flag): this router has no REST plugin")
    p.add_argument("--log-level", default=os.environ.get("TWINLOOP_LOG", "INFO"))
    args = p.parse_args(argv)
    setup_logging(args.log_level, "router", os.environ.get("TWINLOOP_LOG_FORMAT", "text"))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    if args.config:
        config = zenoh.Config.from_file(args.config)
        if args.listen:
            config.insert_json5("listen/endpoints", json.dumps(args.listen))
        if args.connect:
            config.insert_json5("connect/endpoints", json.dumps(args.connect))
        endpoints = json.loads(config.get_json("listen/endpoints"))
        init_zenoh_log()
        router = zenoh.open(config)
    else:
        endpoints = args.listen or ["tcp/0.0.0.0:7447"]
        router = open_router(endpoints, connect=args.connect or [])
    ready = os.environ.get("TWINLOOP_READY_FILE")
    if ready:
        Path(ready).write_text(f"router {os.getpid()}\n")
    log.info("Zenoh router listening on %s%s", ", ".join(endpoints),
             f", linked to {', '.join(args.connect)}" if args.connect else "")
    stop.wait()
    router.close()
    if ready:
        Path(ready).unlink(missing_ok=True)
    return 0
