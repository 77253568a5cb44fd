"""Two sites linked router to router, each its own compose project on its own Docker network: the edge (compose.yaml's
router, PT, RSUs and 3 vehicle agents) and the twin's site (compose.twin-site.yaml: its own router, linked to the
edge's, the twin and the orchestrator). The two routers share one more network, the link, and nothing else does.

A REST trigger on the twin's site reaches `synced` across the link (the snapshot's and the sync's sizes and times
are written to build/two-sites.json); then the link is cut (`docker network disconnect`) while a job trains: the
edge runs on (its ticks and tasks go on, seen through its own router), the twin's site says the PT does not answer
and the job fails with its reason; the link back, the next trigger syncs. Both projects and the link go without
a trace.

Runs wherever a Docker engine answers; under TWINLOOP_REQUIRE_DOCKER=1 (.ci/run with an engine) it must.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import uuid
from pathlib import Path

import pytest
from helpers import docker_problem, http, status, wait_for

from proto import decode
from proto.messages import TickMetrics
from services.common import Credentials, Service
from services.launcher import free_port
from services.router.credentials import write_credentials

pytestmark = [pytest.mark.slow, pytest.mark.docker]
ROOT = Path(__file__).resolve().parents[2]
EDGE, TWIN = f"tledge{os.getpid()}", f"tltwin{os.getpid()}"
LINK_NETWORK = f"tllink{os.getpid()}"
EDGE_ROUTER_NAME = "twinloop-edge"  # the edge router's name on the link, in its certificate
PROBLEM = docker_problem()
if PROBLEM and os.environ.get("TWINLOOP_REQUIRE_DOCKER") != "1":
    pytest.skip(PROBLEM, allow_module_level=True)


def docker(*args: str, env: dict | None = None, timeout: float = 600, check: bool = True) -> str:
    out = subprocess.run(["docker", *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    if check and out.returncode != 0:
        raise AssertionError(f"docker {' '.join(args)} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    return out.stdout


class Sites:
    """The two compose projects: their environments, the twin site's REST port, the edge router's published port."""

    def __init__(self, secrets: Path, build: Path):
        self.secrets, self.token = secrets, (secrets / "rest_token").read_text().strip()
        self.port, self.edge_zenoh_port = free_port(), free_port()
        common = {**os.environ, "TWINLOOP_SECRETS_DIR": str(secrets), "TWINLOOP_SCENARIO": "paper",
                  "TWINLOOP_TIME_SCALE": "0.2", "TWINLOOP_CLOCK": "realtime", "TWINLOOP_SPEED": "2",
                  "TWINLOOP_MODE": "manual", "TWINLOOP_BACKUP_EVERY_S": "5"}
        # the link: each router joins it besides its own project's network (the edge's by the name in its certificate)
        (build / "edge-link.yaml").write_text(json.dumps({
            "services": {"router": {"networks": {"default": {}, "link": {"aliases": [EDGE_ROUTER_NAME]}}}},
            "networks": {"link": {"external": True, "name": LINK_NETWORK}}}))
        (build / "twin-link.yaml").write_text(json.dumps({
            "services": {"router": {"networks": {"default": {}, "link": {}}}},
            "networks": {"link": {"external": True, "name": LINK_NETWORK}}}))
        self.edge = ({**common, "TWINLOOP_ZENOH_PORT": str(self.edge_zenoh_port), "TWINLOOP_PORT": str(free_port())},
                     ["-p", EDGE, "-f", "compose.yaml", "-f", str(build / "edge-link.yaml")])
        self.twin = ({**common, "TWINLOOP_ZENOH_PORT": str(free_port()), "TWINLOOP_PORT": str(self.port),
                      "TWINLOOP_EDGE_ROUTER": f"tls/{EDGE_ROUTER_NAME}:7447"},
                     ["-p", TWIN, "-f", "compose.yaml", "-f", "compose.twin-site.yaml", "-f", str(build / "twin-link.yaml")])

    def compose(self, site: tuple[dict, list[str]], *args: str, check: bool = True) -> str:
        env, files = site
        return docker("compose", *files, *args, env=env, check=check)

    def twin_router(self) -> str:
        return self.compose(self.twin, "ps", "-q", "router").strip()

    def trigger(self, reason: str) -> str:
        code, accepted = http(self.port, "/api/v1/twin/trigger", {"t_dt_s": 20, "reason": reason}, token=self.token)
        assert code == 202, accepted
        return accepted["job_id"]

    def job(self, job_id: str) -> dict:
        return http(self.port, f"/api/v1/twin/jobs/{job_id}")[1]

    def edge_client(self) -> Service:
        """A client of the edge's router through its published port (the orchestrator's credentials)."""
        zenoh_dir = self.secrets / "zenoh"
        return Service("probe", f"tls/127.0.0.1:{self.edge_zenoh_port}", "default", Credentials(
            "orchestrator", (zenoh_dir / "orchestrator").read_text().strip(), str(zenoh_dir / "ca.pem"),
            str(zenoh_dir / "orchestrator.key"), str(zenoh_dir / "orchestrator.pem")))


def left_behind() -> dict[str, list[str]]:
    out = {}
    for kind, cmd in {"containers": ("ps", "-a"), "networks": ("network", "ls"), "volumes": ("volume", "ls")}.items():
        found = []
        for project in (EDGE, TWIN):
            found += docker(*cmd, "--filter", f"label=com.docker.compose.project={project}", "-q").split()
        out[kind] = found
    out["link"] = docker("network", "ls", "--filter", f"name=^{LINK_NETWORK}$", "-q").split()
    return out


@pytest.fixture(scope="module")
def sites():
    if PROBLEM:
        pytest.fail(f"the container tests are required here (TWINLOOP_REQUIRE_DOCKER=1) but cannot run: {PROBLEM}")
    build = subprocess.run(["bash", "docker/build-images.sh"], cwd=ROOT, capture_output=True, text=True, timeout=3600)
    assert build.returncode == 0, f"make images failed:\n{build.stdout[-3000:]}\n{build.stderr[-3000:]}"
    secrets = ROOT / "build" / "sites-test-secrets"  # one folder for both sites, as docs/deployment.md says
    shutil.rmtree(secrets, ignore_errors=True)
    secrets.mkdir(parents=True)
    (secrets / "rest_token").write_text(f"sites-test-{uuid.uuid4().hex}\n")
    (secrets / "rest_token").chmod(0o644)
    write_credentials(secrets, router_names=(EDGE_ROUTER_NAME,))
    s = Sites(secrets, secrets.parent)
    docker("network", "create", LINK_NETWORK)
    try:
        s.compose(s.edge, "up", "-d", "--scale", "vehicle_agent=3", "router", "pt_simulator", "rsu_server",
                  "vehicle_agent")
        s.compose(s.twin, "up", "-d", "--wait", "--wait-timeout", "300", "router", "digital_twin", "orchestrator")
        yield s
    finally:
        for site in (s.twin, s.edge):
            s.compose(site, "down", "-v", "--timeout", "30", check=False)
        docker("network", "rm", LINK_NETWORK, check=False)
    assert left_behind() == {"containers": [], "networks": [], "volumes": [], "link": []}


def test_a_job_syncs_across_the_link_and_a_cut_link_stops_only_the_job(sites: Sites) -> None:
    s = wait_for(lambda: (s := status(sites.port)) and s["clock"]["t"] > 5 and len(s["hosts"]) == 3 and s, 600,
                 "the edge's run seen from the twin's site, on 3 vehicle agents")
    assert s["rsus"] == 16 and set(s["vehicles"].values()) == set(s["hosts"])
    first = sites.trigger("across the link")
    job = wait_for(lambda: (j := sites.job(first)).get("state") in ("synced", "failed") and j, 300, "the first job")
    assert job["state"] == "synced" and job["synced_agents"] > 10, job
    twin = job["twin"]
    measured = {k: twin[k] for k in ("vehicles", "snapshot_bytes", "snapshot_wall_s", "train_wall_s", "sync_bytes",
                                     "sync_wall_s")}
    (ROOT / "build" / "two-sites.json").write_text(json.dumps({"agents_synced": job["synced_agents"], **measured}))
    print(f"across the link: {job['synced_agents']} agents synced; {measured}")
    assert twin["snapshot_bytes"] > 0 and twin["sync_bytes"] > 0

    edge = sites.edge_client()  # the edge as its own router shows it, whatever happens to the link
    ticks: list[TickMetrics] = []
    edge.session.declare_subscriber(edge.keys.metrics_tasks, lambda sample: ticks.append(
        decode(sample.payload.to_bytes(), TickMetrics)))
    try:
        second = sites.trigger("the link will be cut")
        wait_for(lambda: sites.job(second).get("state") == "training", 300, "the second job training")
        docker("network", "disconnect", LINK_NETWORK, sites.twin_router())
        cut_at, seen_at_cut = time.monotonic(), len(ticks)
        code, body = wait_for(lambda: (r := http(sites.port, "/api/v1/status"))[0] == 503 and r, 120,
                              "the twin's site to say the PT does not answer")
        assert "the PT does not answer" in body["detail"], body
        job = wait_for(lambda: (j := sites.job(second)).get("state") in ("synced", "failed") and j, 600,
                       "the job to end with the link cut")
        assert job["state"] == "failed" and job["error"], job
        print(f"with the link cut: the job failed after {time.monotonic() - cut_at:.0f} s: {job['error']}")
        during = ticks[seen_at_cut:]
        assert len(during) > 20 and sum(len(t.tasks) for t in during) > 0, "the edge stopped with the link"
        assert [t.tick for t in during] == sorted(t.tick for t in during)

        docker("network", "connect", LINK_NETWORK, sites.twin_router())
        wait_for(lambda: status(sites.port).get("clock", {}).get("t", 0) > during[-1].t, 180,
                 "the edge's run seen again from the twin's site")
        third = sites.trigger("the link is back")
        job = wait_for(lambda: (j := sites.job(third)).get("state") in ("synced", "failed") and j, 300,
                       "the job after the link came back")
        assert job["state"] == "synced" and job["synced_agents"] > 10, job
        s = status(sites.port)
        assert s["agent_states"] == {"lost": 0, "restored_from_backup": 0}  # the edge lost nothing over the cut
        assert s["ledger"]["failed"] == 0 and s["ledger"]["unaccounted"] == 0
    finally:
        edge.close()
