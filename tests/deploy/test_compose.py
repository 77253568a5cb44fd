"""The whole stack on the real Docker engine through `docker compose` (the Compose v2+ CLI plugin): build
the images, up with 3 vehicle containers, a REST trigger from the host, scaling 3 -> 5 -> 2 mid-run with
every agent's state kept, `docker kill` of a vehicle container, and `down` leaving nothing behind.

Runs wherever a Docker engine answers. Where none does the tests skip, except under
TWINLOOP_REQUIRE_DOCKER=1 (set by .ci/run on machines with an engine), where they fail instead.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import urllib.request
import uuid
from dataclasses import replace
from pathlib import Path

import pytest
from helpers import build_images, docker_problem, http, services_run, status, wait_for

from proto import decode_agent_blob, encode
from proto.messages import (
    Control,
    DecideReply,
    Done,
    Held,
    Hold,
    Release,
    RsuStatusRequest,
    RunInfo,
    TickMetrics,
)
from services.common import Credentials, Service
from services.launcher import free_port
from services.router.credentials import write_credentials
from services.settings import RouterLink
from twinloop.layout import Layout
from twinloop.scenario import load_scenario

pytestmark = [pytest.mark.slow, pytest.mark.docker]
ROOT = Path(__file__).resolve().parents[2]
TIME_SCALE = "0.15"  # the paper scenario at 0.15 of its length, 2x real time: ~4.5 min, every fault test inside it
PROJECT = f"tltest{os.getpid()}"
SCENARIO = "paper"


PROBLEM = docker_problem()
if PROBLEM and os.environ.get("TWINLOOP_REQUIRE_DOCKER") != "1":
    pytest.skip(PROBLEM, allow_module_level=True)


def compose(*args: str, env: dict, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run(["docker", "compose", *args], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=timeout)
    if check and out.returncode != 0:
        raise AssertionError(f"docker compose {' '.join(args)} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    return out


def containers(env: dict, service: str) -> list[str]:
    return compose("ps", "-q", service, env=env).stdout.split()


class Deployment:
    def __init__(self, port: int, zenoh_port: int, env: dict, token: str, secrets: Path):
        self.port, self.zenoh_port, self.env, self.token = port, zenoh_port, env, token
        self.secrets = secrets
        self.layout = Layout.of(load_scenario(SCENARIO))

    @property
    def endpoint(self) -> str:
        return f"tls/127.0.0.1:{self.zenoh_port}"  # the router speaks TLS only; its certificate names 127.0.0.1

    def credentials(self, role: str) -> Credentials:
        """A role's Zenoh credentials, as `make secrets` wrote them for the deployment's services (with its CA)."""
        zenoh_dir = self.secrets / "zenoh"
        return Credentials(role, (zenoh_dir / role).read_text().strip(), str(zenoh_dir / "ca.pem"),
                           str(zenoh_dir / f"{role}.key"), str(zenoh_dir / f"{role}.pem"))

    def client(self, role: str = "twin", **kw) -> Service:
        """A client of the deployment's router through its published port, with a role's credentials."""
        return Service("probe", self.endpoint, "default", self.credentials(role), **kw)

    def run_info(self) -> RunInfo:
        svc = self.client()
        try:
            return svc.request(svc.keys.pt_scenario, None, RunInfo, timeout=10)[0]
        finally:
            svc.close()

    def versions(self) -> dict[str, tuple[int, int]]:
        """Every present vehicle's (weight version, replay size), read over Zenoh from the host through
        the router's published port, with the twin's credentials (only the twin and the PT may read agents)."""
        svc = self.client()
        try:
            out = {}
            for blob in svc.request(svc.keys.agent_state_all, None, None, timeout=30):
                vid, version, state = decode_agent_blob(blob, self.layout.signature)
                out[vid] = (version, len(state["replay"]["a"]))
            return out
        finally:
            svc.close()


@pytest.fixture(scope="module")
def deployment():
    if PROBLEM:
        pytest.fail(f"the container tests are required here (TWINLOOP_REQUIRE_DOCKER=1) but cannot run: {PROBLEM}")
    build_images()
    port, zenoh_port = free_port(), free_port()
    # the run's scenario is a user file mounted into the PT (the shipped paper scenario under another name)
    scenarios = ROOT / "build" / "compose-test-scenarios"
    scenarios.mkdir(parents=True, exist_ok=True)
    scenarios.chmod(0o755)  # the containers run as an unprivileged user
    text = (ROOT / "src/twinloop/scenarios" / f"{SCENARIO}.yaml").read_text()
    (scenarios / "mine.yaml").write_text(text.replace(f"name: {SCENARIO}\n", "name: compose-test\n", 1))
    (scenarios / "mine.yaml").chmod(0o644)
    secrets = ROOT / "build" / "compose-test-secrets"  # the REST token, as `make secrets` writes it
    secrets.mkdir(parents=True, exist_ok=True)
    (secrets / "rest_token").write_text(f"compose-test-{uuid.uuid4().hex}\n")
    (secrets / "rest_token").chmod(0o644)
    shutil.rmtree(secrets / "zenoh", ignore_errors=True)  # this deployment's own Zenoh credentials
    write_credentials(secrets)
    env = {**os.environ, "TWINLOOP_SECRETS_DIR": str(secrets), "TWINLOOP_PROJECT": PROJECT, "TWINLOOP_PORT": str(port), "TWINLOOP_ZENOH_PORT": str(zenoh_port),
           "TWINLOOP_SCENARIO_DIR": str(scenarios), "TWINLOOP_SCENARIO": "/scenarios/mine.yaml",
           "TWINLOOP_TIME_SCALE": TIME_SCALE, "TWINLOOP_CLOCK": "realtime",
           "TWINLOOP_SPEED": "2", "TWINLOOP_METHOD": "online", "TWINLOOP_BACKUP_EVERY_S": "5",
           "TWINLOOP_CHECKPOINT_EVERY_S": "10"}
    start = time.monotonic()
    compose("up", "-d", "--scale", "vehicle_agent=3", "--wait", "--wait-timeout", "300", env=env)
    print(f"compose up to ready: {time.monotonic() - start:.1f} s")
    try:
        yield Deployment(port, zenoh_port, env, (secrets / "rest_token").read_text().strip(), secrets)
    finally:
        if os.environ.get("TWINLOOP_KEEP_COMPOSE") != "1":
            compose("down", "-v", "--timeout", "30", env=env, check=False)


def test_up_serves_rest_and_places_vehicles(deployment: Deployment) -> None:
    assert http(deployment.port, "/healthz") == (200, {"status": "ok"})
    s = wait_for(lambda: (s := status(deployment.port)) and s["clock"]["t"] > 5 and len(s["hosts"]) == 3 and s,
                 120, "the run to start on 3 vehicle containers")
    assert s["rsus"] == 16 and not s["clock"]["held"]
    assert deployment.run_info().scenario["name"] == f"compose-test@{TIME_SCALE}"  # the mounted file, not a shipped one
    assert set(s["vehicles"].values()) == set(s["hosts"])  # every container holds vehicles
    assert len(containers(deployment.env, "vehicle_agent")) == 3


def test_the_router_lets_in_only_the_services_each_with_its_own_rules(deployment: Deployment) -> None:
    """The deployment's router (its configuration from `make secrets`): it speaks only TLS (a plain TCP client
    does not get in); a client without credentials, or with a wrong password, or that does not know the
    deployment's certificate authority, or that has no certificate of its own from it (mutual TLS) cannot
    connect through the published port; one with the PT's password and a host's certificate gets none of the PT's
    rules (a role's rules need its password and its certificate). A client with a vehicle
    host's credentials tries every one-message attack outside a host's rules (stop the run, set the temperature,
    read or overwrite an agent, release a vehicle, drain an RSU, ask a host to decide, read Phi; forge the run's
    end, a hold and a tick's metrics): the router drops each; then it answers every host's decisions and every
    agent's state as a second host would: the PT counts each such reply as from a session that does not answer
    for that host and drops it. The run goes on with its hosts, nothing malformed reached a service."""
    pt = deployment.credentials("pt")
    attempts = [(deployment.endpoint, None), (deployment.endpoint, replace(pt, password="not-its-password")),
                (deployment.endpoint, replace(pt, ca_file=None)),  # it does not know the authority
                (deployment.endpoint, replace(pt, key_file=None, certificate_file=None)),  # no certificate of its own
                (f"tcp/127.0.0.1:{deployment.zenoh_port}", pt)]
    for endpoint, credentials in attempts:
        with pytest.raises(RuntimeError, match="cannot reach the Zenoh router"):
            Service("stranger", endpoint, "default", credentials, link=RouterLink(connect_s=3))
    before = status(deployment.port)
    run_id, hosts = before["ledger"]["run_id"], sorted(before["hosts"])
    host_certificate = deployment.credentials("host")
    mixed = Service("mixed", deployment.endpoint, "default", replace(
        pt, key_file=host_certificate.key_file, certificate_file=host_certificate.certificate_file))
    try:  # the PT's own rules would let this query reach the host (which refuses an empty decide)
        assert list(mixed.session.get(mixed.keys.host_decide(hosts[0]), timeout=3)) == []
    finally:
        mixed.close()
    host = deployment.client("host")
    k = host.keys
    try:
        queries = [(k.pt_control, Control(op="stop")), (k.pt_control, Control(op="set_temperature", value=9.0)),
                   (k.agent_state_all, None), (k.host_release(hosts[0]), Release(vid="veh0001", epoch=1, tick=1)),
                   (k.rsu_status(0), RsuStatusRequest(tick=10**6)), (k.host_decide(hosts[0]), None),
                   (k.pt_snapshot, None)]
        for key, msg in queries:
            replies = list(host.session.get(key, payload=None if msg is None else encode(msg), timeout=3))
            assert replies == [], f"{key} answered a host's query"
        for key, msg in [(k.pt_done, Done(run_id=run_id, tick=2, t=1.0, tasks=0)),
                         (k.pt_held, Held(run_id=run_id, tick=99, t=49.5, holds=[Hold(kind="trigger", hold_id="forger.1", job_id="x")])),
                         (k.metrics_tasks, TickMetrics(run_id=run_id, tick=99999, t=1.0, tasks=[],
                                                       generated_total=10**6, server_rate_hz=[1e9] * 16, vehicles=1))]:
            host.session.put(key, encode(msg))
        host.serve(f"{k.root}/host/*/decide", lambda q: encode(DecideReply(decisions=[])))
        host.serve(k.agent_state_all, lambda q: b"forged")
        wait_for(lambda: sum(n for key, n in status(deployment.port)["pt_rejected_payloads"].items()
                             if key.endswith("/decide")) > 10, 60, "the PT dropping the forged decisions")
    finally:
        host.close()
    after = wait_for(lambda: (s := status(deployment.port))["clock"]["t"] > before["clock"]["t"] + 5 and s, 60,
                     "the run going on")
    assert after["rejected_payloads"] == {} and sorted(after["hosts"]) == hosts and after["ledger"]["failed"] == 0


def test_the_dashboard_is_served_from_the_orchestrators_image(deployment: Deployment) -> None:
    """The page, plotly.js (from the image's plotly package) and the map's network (netgenerate in the image)."""
    base = f"http://127.0.0.1:{deployment.port}"
    with urllib.request.urlopen(base + "/", timeout=10) as page:
        assert b"/dashboard/plotly.min.js" in page.read()
    with urllib.request.urlopen(base + "/dashboard/plotly.min.js", timeout=10) as js:
        assert len(js.read()) > 1_000_000
    code, network = http(deployment.port, "/api/v1/dashboard/network")
    assert code == 200 and len(network["rsus"]) == 16 and len(network["edges"]) > 100
    code, state = http(deployment.port, "/api/v1/dashboard/state")
    assert code == 200 and state["live"] and state["scenario"] == f"compose-test@{TIME_SCALE}"


def test_rest_trigger_syncs_every_vehicle(deployment: Deployment) -> None:
    port = deployment.port
    code, body = http(port, "/api/v1/twin/trigger", {"t_dt_s": 20})  # the compose secret's token is required
    assert code == 401 and http(port, "/api/v1/twin/jobs") == (200, [])
    code, body = http(port, "/api/v1/twin/trigger", {"t_dt_s": -1}, token=deployment.token)
    assert code == 422 and "t_dt_s" in json.dumps(body)
    code, acc = http(port, "/api/v1/twin/trigger", {"t_dt_s": 20, "reason": "compose test"}, token=deployment.token)
    assert code == 202, acc
    job = wait_for(lambda: (j := http(port, f"/api/v1/twin/jobs/{acc['job_id']}")[1]).get("state") in
                   ("synced", "failed") and j, 180, "the REST job to sync")
    assert job["state"] == "synced", job
    synced_at = job["synced_agents"]
    assert synced_at > 10
    # every vehicle of the fleet has its agent: read both until they are of one moment (the fleet grows and shrinks,
    # and the status is the orchestrator's last view, up to status_refresh_s old)
    versions = wait_for(lambda: (v := deployment.versions()) and set(v) == set(status(port).get("vehicles", {}))
                        and v, 60, "the agents read to be those of the fleet the status shows")
    fresh = {v for v, (ver, _) in versions.items() if ver < 1}
    # vehicles that joined after the sync start fresh (version 0); every other one took the twin's weights
    assert len(versions) - len(fresh) >= synced_at - 5


def test_scale_up_and_down_keeps_agent_state(deployment: Deployment) -> None:
    port, env = deployment.port, deployment.env
    compose("up", "-d", "--scale", "vehicle_agent=5", "--no-recreate", "--wait", "--wait-timeout", "180", env=env)
    s = wait_for(lambda: (s := status(port)) and len(s.get("hosts", [])) == 5
                 and len(set(s["vehicles"].values())) == 5 and s, 120, "vehicles on 5 containers")
    before = deployment.versions()
    compose("up", "-d", "--scale", "vehicle_agent=2", "--no-recreate", "--wait", "--wait-timeout", "180", env=env)
    s = wait_for(lambda: (s := status(port)) and len(s.get("hosts", [])) == 2
                 and len(set(s["vehicles"].values())) == 2 and s, 120, "vehicles back on 2 containers")
    assert len(containers(env, "vehicle_agent")) == 2
    assert s["agent_states"]["lost"] == 0  # graceful: every vehicle went back with its agent
    after = deployment.versions()
    kept = set(before) & set(after)
    assert len(kept) >= 10
    for vid in kept:  # same weights version, and experience only grew: the state moved, not a fresh agent
        assert after[vid][0] == before[vid][0], vid
        assert after[vid][1] >= before[vid][1], vid


KILL_RSU_4 = ("import os, signal; pid = next(p for p in os.listdir('/proc') if p.isdigit() and "
              "b'--server\\x004\\x00' in open(f'/proc/{p}/cmdline', 'rb').read()); os.kill(int(pid), signal.SIGKILL)")


def test_a_killed_rsu_process_and_a_restarted_orchestrator_lose_no_task(deployment: Deployment) -> None:
    """SIGKILL one RSU process inside the rsu_server container (its supervisor starts it again and the PT restores
    its queue), then `docker compose restart orchestrator` (the new one takes up its ledger from the results
    volume and gets the ticks it missed from the PT's history): the run goes on with no task unaccounted."""
    port, env = deployment.port, deployment.env
    compose("exec", "-T", "rsu_server", "python", "-c", KILL_RSU_4, env=env)
    t = status(port)["clock"]["t"]
    wait_for(lambda: status(port)["clock"]["t"] > t + 10 and status(port)["rsus"] == 16, 120,
             "the run to go on with all 16 RSUs")
    before = status(port)["ledger"]
    compose("restart", "orchestrator", env=env)
    wait_for(lambda: http(port, "/healthz")[0] == 200, 120, "the restarted orchestrator")
    after = wait_for(lambda: (s := status(port)) and s["ledger"]["generated"] > before["generated"] + 20 and s, 120,
                     "new ticks recorded by the restarted orchestrator")["ledger"]
    assert after["unaccounted"] == 0 and after["failed"] == 0 and after["completed"] >= before["completed"]
    assert after["run_id"] == before["run_id"]


def crash(marker: str) -> str:
    """A script that SIGKILLs the process whose command line holds `marker` (a container's main process: the child
    of docker-init, pid 1, whose command line holds it too and which a signal from inside cannot kill), never
    itself; run with `compose exec`, it dies with the container."""
    return ("import os, signal; pid = next(p for p in os.listdir('/proc') if p.isdigit() and int(p) not in "
            f"(1, os.getpid()) and {marker.encode()!r} in open(f'/proc/{{p}}/cmdline', 'rb').read()); "
            "os.kill(int(pid), signal.SIGKILL)")


def restart_count(container: str) -> int:
    return int(subprocess.run(["docker", "inspect", "-f", "{{.RestartCount}}", container], capture_output=True,
                              text=True, check=True).stdout)


def test_a_crashed_rsu_container_is_restarted_and_loses_no_task(deployment: Deployment) -> None:
    """SIGKILL the rsu_server container's main process (the supervisor of the 16 RSU processes): the container
    exits non-zero, compose's restart policy starts it again, and the PT restores every RSU's queue from its
    mirror when its token is back: the run goes on with all 16 and no task failed or unaccounted."""
    port, env = deployment.port, deployment.env
    before = status(port)
    container = containers(env, "rsu_server")[0]
    assert restart_count(container) == 0
    compose("exec", "-T", "rsu_server", "python", "-c", crash("services.rsu_server\x00--all\x00"), env=env,
            check=False)  # dies with it
    wait_for(lambda: restart_count(container) == 1, 60, "the restart policy to start the crashed container again")
    wait_for(lambda: (s := status(port)).get("rsus") == 16 and s["clock"]["t"] > before["clock"]["t"] + 10, 180,
             "the restarted container's 16 RSUs and the run going on")
    ledger = status(port)["ledger"]
    assert ledger["failed"] == 0 and ledger["unaccounted"] == 0 and ledger["run_id"] == before["ledger"]["run_id"]


def test_a_crashed_pt_container_resumes_its_run_from_its_checkpoint(deployment: Deployment) -> None:
    """SIGKILL the pt_simulator container's main process: the container exits non-zero, compose's restart policy
    starts it again, and the PT finds its checkpoint on its volume and resumes the run under its run id (the world
    replayed, every RSU and vehicle placed again from the checkpoint): the run goes on with no task failed, none
    unaccounted, none recorded twice."""
    port, env = deployment.port, deployment.env
    before = status(port)
    container = containers(env, "pt_simulator")[0]
    assert restart_count(container) == 0 and before["clock"]["incarnation"] == 0
    compose("exec", "-T", "pt_simulator", "python", "-c", crash("-m\x00services.pt_simulator\x00"), env=env,
            check=False)
    wait_for(lambda: restart_count(container) == 1, 60, "the restart policy to start the crashed container again")
    after = wait_for(lambda: (s := status(port)).get("clock", {}).get("incarnation") == 1 and
                     s["clock"]["t"] > before["clock"]["t"] + 10 and s, 180, "the resumed run going on")
    ledger = after["ledger"]
    assert ledger["run_id"] == before["ledger"]["run_id"] and ledger["failed"] == 0
    assert ledger["unaccounted"] == 0 and ledger["duplicates_refused"] == 0


def test_killed_container_vehicles_rehomed_and_run_completes(deployment: Deployment, tmp_path: Path) -> None:
    port, env = deployment.port, deployment.env
    victim = containers(env, "vehicle_agent")[0]
    s0 = status(port)
    subprocess.run(["docker", "kill", victim], check=True, capture_output=True)
    s = wait_for(lambda: (s := status(port)) and len(s.get("hosts", [])) == 1
                 and len(set(s["vehicles"].values())) == 1 and s, 120, "the victim's vehicles re-homed")
    assert s["agent_states"]["restored_from_backup"] > s0["agent_states"]["restored_from_backup"]
    # the PT's end as the status thread next hears it (the outputs flag is the orchestrator's own, at once)
    done = wait_for(lambda: (s := status(port)) and s.get("outputs_written") and s["clock"]["done"] and s, 600,
                    "the run end", step=2)
    assert done["ledger"]["unaccounted"] == 0
    compose("cp", "orchestrator:/results", str(tmp_path / "results"), env=env)
    assert (tmp_path / "results" / "tasks.csv").stat().st_size > 10_000
    assert (tmp_path / "results" / "table.md").exists()
    curves = tmp_path / "results" / "tensorboard" / "online-seed1"  # the orchestrator's and the twin's, one volume
    assert list((curves / "physical").glob("events.out.tfevents.*"))
    assert list(curves.glob("twin-*/events.out.tfevents.*")), sorted(p.name for p in curves.iterdir())
    meta = services_run(tmp_path / "results" / "run.json")
    assert meta["ledger"]["unaccounted"] == 0 and meta["pt"]["rsu_restores"] >= 1 and meta["incomplete"] is None


def test_down_leaves_nothing(deployment: Deployment) -> None:
    env = deployment.env
    compose("down", "--timeout", "30", env=env)
    label = f"label=com.docker.compose.project={PROJECT}"
    ls = lambda kind: subprocess.run(["docker", kind, "ls", "-q", "--filter", label], capture_output=True,  # noqa: E731
                                     text=True, check=True).stdout.split()
    assert subprocess.run(["docker", "ps", "-aq", "--filter", label], capture_output=True, text=True).stdout == ""
    assert ls("network") == []
    assert ls("volume") != []  # plain `down` keeps the results volume
    compose("down", "-v", env=env)
    assert ls("volume") == []
