"""services/router/service.py: the project's router (the offline image's) linked to another site's router with `-e`,
each run from the configuration `make secrets` writes: a client of one site reaches the other's publications,
queryables and liveliness tokens across the link, each site's rules still bite on its own router, and a router
without the link's password gets nothing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from helpers import wait_for

from services.common import Credentials, open_session
from services.launcher import free_port
from services.router.credentials import write_credentials

ROOT = Path(__file__).resolve().parents[3]
MOUNTED = {"zenoh_users": "users.txt", "zenoh_router_key": "router.key", "zenoh_router_cert": "router.pem",
           "zenoh_ca": "ca.pem"}


def local_config(out: Path, link_password: str | None = None, site: str = "router.json5", rules: bool = True) -> Path:
    """A site's router configuration (the edge's router.json5, or router-twin-site.json5) with the files where they
    are here, not where compose mounts them."""
    text = (out / site).read_text()
    for secret, name in MOUNTED.items():
        text = text.replace(f"/run/secrets/{secret}", str(out / name))
    config = json.loads(text)
    if link_password is not None:
        config["transport"]["auth"]["usrpwd"]["password"] = link_password
    config["access_control"]["enabled"] = rules
    path = out.parent / f"{Path(site).stem}-{link_password or 'local'}{'' if rules else '-open'}.json5"
    path.write_text(json.dumps(config))
    return path


def start_router(config: Path, port: int, ready: Path, *link: str) -> subprocess.Popen:
    args = ["-c", str(config), "-l", f"tls/127.0.0.1:{port}", *(a for e in link for a in ("-e", e))]
    proc = subprocess.Popen([sys.executable, "-m", "services.router", *args], cwd=ROOT,
                            env={**os.environ, "TWINLOOP_READY_FILE": str(ready), "TWINLOOP_LOG": "WARNING"})
    wait_for(lambda: ready.exists() or proc.poll() is not None, 30, "the router ready")
    assert proc.poll() is None, f"the router exited with {proc.returncode}"
    return proc


def test_two_sites_linked_router_to_router_reach_each_other_and_keep_their_rules(tmp_path: Path) -> None:
    out = write_credentials(tmp_path)
    edge_port, twin_port, forged_port = free_port(), free_port(), free_port()
    edge = start_router(local_config(out), edge_port, tmp_path / "edge.ready")
    twin_config = local_config(out, site="router-twin-site.json5")  # it admits from the link what the edge's roles send
    twin_site = start_router(twin_config, twin_port, tmp_path / "twin.ready", f"tls/localhost:{edge_port}")
    forged = start_router(local_config(out, link_password="not-the-link-password", site="router-twin-site.json5"),
                          forged_port, tmp_path / "forged.ready", f"tls/localhost:{edge_port}")
    open_port = free_port()  # a twin's-site router that checks nothing (it has the link's certificate and password)
    open_router = start_router(local_config(out, site="router-twin-site.json5", rules=False), open_port,
                               tmp_path / "open.ready", f"tls/localhost:{edge_port}")

    def client(role: str, port: int):
        return open_session(f"tls/localhost:{port}", 10, Credentials(
            role, (out / role).read_text().strip(), str(out / "ca.pem"), str(out / f"{role}.key"), str(out / f"{role}.pem")))

    sessions = []
    try:
        pt, edge_watch = client("pt", edge_port), client("orchestrator", edge_port)
        orchestrator, twin, behind_forged, behind_open = (client(r, p) for r, p in (
            ("orchestrator", twin_port), ("twin", twin_port), ("orchestrator", forged_port), ("twin", open_port)))
        sessions = [pt, edge_watch, orchestrator, twin, behind_forged, behind_open]
        root = "twinloop/d"
        token = pt.liveliness().declare_token(f"{root}/alive/pt/pt")  # kept: a dropped token is undeclared
        scenario = pt.declare_queryable(f"{root}/pt/scenario", lambda q: q.reply(q.key_expr, b"scenario" * 4096))
        heard: dict[str, list[bytes]] = {"edge": [], "twin site": [], "forged": []}
        arrived = threading.Event()
        for name, session in (("edge", edge_watch), ("twin site", orchestrator), ("forged", behind_forged)):
            session.declare_subscriber(f"{root}/pt/fleet", lambda s, n=name: (heard[n].append(s.payload.to_bytes()),
                                                                               arrived.set()))
        wait_for(lambda: any(r.ok for r in orchestrator.liveliness().get(f"{root}/alive/pt/pt", timeout=1)), 30,
                 "the edge's PT token seen on the twin's site")
        twin.put(f"{root}/pt/fleet", b"forged by the twin")  # its role may not: its own router drops it
        wait_for(lambda: any(r.ok for r in behind_open.liveliness().get(f"{root}/alive/pt/pt", timeout=1)), 30,
                 "the open router's link")
        behind_open.put(f"{root}/pt/fleet", b"forged across the link")  # no twin's-site role may: the edge drops it
        time.sleep(0.5)
        pt.put(f"{root}/pt/fleet", b"fleet")
        assert arrived.wait(10)
        time.sleep(1.0)
        assert heard == {"edge": [b"fleet"], "twin site": [b"fleet"], "forged": []}
        replies = [r.ok.payload.to_bytes() for r in twin.get(f"{root}/pt/scenario", timeout=5) if r.ok]
        assert replies == [b"scenario" * 4096]  # a query and its reply cross the link
        assert not [r for r in behind_forged.liveliness().get(f"{root}/alive/pt/pt", timeout=2) if r.ok]
        token.undeclare()
        scenario.undeclare()
    finally:
        for session in sessions:
            session.close()
        for proc in (open_router, forged, twin_site, edge):
            proc.terminate()
            proc.wait(timeout=10)
