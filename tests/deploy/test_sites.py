"""Two sites linked router to router, each its own compose project on its own Docker network: the edge (compose.yaml's
router, PT, RSUs and 3 vehicle agents) and the twin's site (compose.twin-site.yaml: its own router, linked to the
edge's, the twin and the orchestrator). The two routers share one more network, the link, and nothing else does.

A REST trigger on the twin's site reaches `synced` across the link (the snapshot's and the sync's sizes and times
are printed); then the link is cut (`docker network disconnect`) while a job trains: the
edge runs on (its ticks and tasks go on, seen through its own router), the twin's site says the PT does not answer
and the job fails with its reason; the link back, the next trigger syncs. Both projects and the link go without
a trace.

Runs wherever a Docker engine answers; under TWINLOOP_REQUIRE_DOCKER=1 (.ci/run with an engine) it must.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest
from helpers import build_images, docker_problem, wait_for

from proto import decode
from proto.messages import TickMetrics
from services.bench import TwoSites

pytestmark = [pytest.mark.slow, pytest.mark.docker]
ROOT = Path(__file__).resolve().parents[2]
TAG = f"tlsites{os.getpid()}"
PROBLEM = docker_problem()
if PROBLEM and os.environ.get("TWINLOOP_REQUIRE_DOCKER") != "1":
    pytest.skip(PROBLEM, allow_module_level=True)


def left_behind(sites: TwoSites) -> dict[str, list[str]]:
    def ids(*cmd: str) -> list[str]:
        return subprocess.run(["docker", *cmd, "-q"], capture_output=True, text=True, check=True).stdout.split()

    out = {kind: [i for p in sites.projects for i in ids(*cmd, "--filter", f"label=com.docker.compose.project={p}")]
           for kind, cmd in {"containers": ("ps", "-a"), "networks": ("network", "ls"), "volumes": ("volume", "ls")}.items()}
    out["link"] = ids("network", "ls", "--filter", f"name=^{sites.link}$")
    return out


@pytest.fixture(scope="module")
def sites():
    if PROBLEM:
        pytest.fail(f"the container tests are required here (TWINLOOP_REQUIRE_DOCKER=1) but cannot run: {PROBLEM}")
    build_images()
    secrets = TwoSites.write_secrets(ROOT / "build" / "sites-test-secrets")  # one folder for both sites
    s = TwoSites(secrets, {"TWINLOOP_SCENARIO": "paper", "TWINLOOP_TIME_SCALE": "0.2", "TWINLOOP_CLOCK": "realtime",
                           "TWINLOOP_SPEED": "2", "TWINLOOP_METHOD": "online", "TWINLOOP_BACKUP_EVERY_S": "5"}, TAG)
    try:
        s.up()
        yield s
    finally:
        s.down()
    assert left_behind(s) == {"containers": [], "networks": [], "volumes": [], "link": []}


def test_a_job_syncs_across_the_link_and_a_cut_link_stops_only_the_job(sites: TwoSites) -> None:
    s = wait_for(lambda: (s := sites.status()) and s["clock"]["t"] > 5 and len(s["hosts"]) == 3 and s, 600,
                 "the edge's run seen from the twin's site, on 3 vehicle agents")
    assert s["rsus"] == 16 and set(s["vehicles"].values()) == set(s["hosts"])
    job = sites.wait_job(sites.trigger("across the link"), 300)
    assert job["state"] == "synced" and job["synced_agents"] > 10, job
    twin = job["twin"]
    measured = {k: twin[k] for k in ("vehicles", "snapshot_bytes", "snapshot_wall_s", "train_wall_s", "sync_bytes",
                                     "sync_wall_s")}
    print(f"across the link: {job['synced_agents']} agents synced; {measured}")
    assert twin["snapshot_bytes"] > 0 and twin["sync_bytes"] > 0

    edge = sites.edge_client()  # the edge as its own router shows it, whatever happens to the link
    ticks: list[TickMetrics] = []
    edge.session.declare_subscriber(edge.keys.metrics_tasks, lambda sample: ticks.append(
        decode(sample.payload.to_bytes(), TickMetrics)))
    try:
        second = sites.trigger("the link will be cut")
        wait_for(lambda: sites.job(second).get("state") == "training", 300, "the second job training")
        sites.cut()
        cut_at, seen_at_cut = time.monotonic(), len(ticks)
        code, body = wait_for(lambda: (r := sites.rest("/api/v1/status"))[0] == 503 and r, 120,
                              "the twin's site to say the PT does not answer")
        assert "the PT does not answer" in body["detail"], body
        job = sites.wait_job(second, 600)
        assert job["state"] == "failed" and job["error"], job
        print(f"with the link cut: the job failed after {time.monotonic() - cut_at:.0f} s: {job['error']}")
        during = ticks[seen_at_cut:]
        assert len(during) > 20 and sum(len(t.tasks) for t in during) > 0, "the edge stopped with the link"
        assert [t.tick for t in during] == sorted(t.tick for t in during)

        sites.mend()
        wait_for(lambda: sites.status().get("clock", {}).get("t", 0) > during[-1].t, 180,
                 "the edge's run seen again from the twin's site")
        job = sites.wait_job(sites.trigger("the link is back"), 300)
        assert job["state"] == "synced" and job["synced_agents"] > 10, job
        s = sites.status()
        assert s["agent_states"] == {"lost": 0, "restored_from_backup": 0}  # the edge lost nothing over the cut
        assert s["ledger"]["failed"] == 0 and s["ledger"]["unaccounted"] == 0
    finally:
        edge.close()
