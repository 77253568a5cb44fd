"""The deployment as a Docker Swarm stack (services/swarm.py's file from compose.yaml) on this machine's engine: a
single-node swarm (created here unless one exists, and left as found) labelled with both roles, `docker stack
deploy`, a REST trigger reaching `synced`, the vehicle agents scaled 3 -> 5 -> 2 with no agent state lost, and
`docker stack rm` leaving nothing of the stack behind.

Runs wherever a Docker engine answers; under TWINLOOP_REQUIRE_DOCKER=1 (.ci/run with an engine) it must.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import uuid
from pathlib import Path

import pytest
import yaml
from helpers import build_images, docker_problem, http, status, wait_for

from services.launcher import free_port
from services.router.credentials import write_credentials
from services.swarm import compose_config, stack

pytestmark = [pytest.mark.slow, pytest.mark.docker]
ROOT = Path(__file__).resolve().parents[2]
STACK = f"tlswarm{os.getpid()}"
LABELS = ("twinloop.edge", "twinloop.twin")
PROBLEM = docker_problem()
if PROBLEM and os.environ.get("TWINLOOP_REQUIRE_DOCKER") != "1":
    pytest.skip(PROBLEM, allow_module_level=True)


def docker(*args: str, timeout: float = 300, check: bool = True) -> str:
    out = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)
    if check and out.returncode != 0:
        raise AssertionError(f"docker {' '.join(args)} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    return out.stdout


def left_of_the_stack() -> dict[str, list[str]]:
    """Every object of the stack the engine still has (containers, services, networks, secrets, volumes)."""
    label = f"label=com.docker.stack.namespace={STACK}"
    return {kind: docker(*cmd, "--filter", label, "-q").split() for kind, cmd in {
        "services": ("service", "ls"), "containers": ("ps", "-a"), "networks": ("network", "ls"),
        "secrets": ("secret", "ls"), "volumes": ("volume", "ls")}.items()}


@pytest.fixture(scope="module")
def swarm():
    """This engine as a one-node swarm with both roles' labels; what the test added is undone after it."""
    if PROBLEM:
        pytest.fail(f"the container tests are required here (TWINLOOP_REQUIRE_DOCKER=1) but cannot run: {PROBLEM}")
    created = docker("info", "--format", "{{.Swarm.LocalNodeState}}").strip() != "active"
    if created:
        docker("swarm", "init", "--advertise-addr", "127.0.0.1")
    node = docker("info", "--format", "{{.Swarm.NodeID}}").strip()
    had = yaml.safe_load(docker("node", "inspect", node, "--format", "{{json .Spec.Labels}}")) or {}
    docker("node", "update", *(f"--label-add={label}=true" for label in LABELS), node)
    try:
        yield node
    finally:
        if created:
            docker("swarm", "leave", "--force", check=False)
        else:
            docker("node", "update", *(f"--label-rm={label}" for label in LABELS if label not in had), node,
                   check=False)


def test_the_stack_deploys_syncs_scales_and_goes_without_a_trace(swarm) -> None:
    build_images()
    secrets = ROOT / "build" / "swarm-test-secrets"
    shutil.rmtree(secrets, ignore_errors=True)
    secrets.mkdir(parents=True)
    (secrets / "rest_token").write_text(f"swarm-test-{uuid.uuid4().hex}\n")
    (secrets / "rest_token").chmod(0o644)
    write_credentials(secrets)
    token, port = (secrets / "rest_token").read_text().strip(), free_port()
    env = {**os.environ, "TWINLOOP_SECRETS_DIR": str(secrets), "TWINLOOP_PORT": str(port),
           "TWINLOOP_ZENOH_PORT": str(free_port()), "TWINLOOP_SCENARIO": "paper", "TWINLOOP_TIME_SCALE": "0.2",
           "TWINLOOP_CLOCK": "realtime", "TWINLOOP_SPEED": "2", "TWINLOOP_METHOD": "online",
           "TWINLOOP_BACKUP_EVERY_S": "5", "TWINLOOP_VEHICLE_AGENTS": "3"}
    stack_file = secrets.parent / f"{STACK}.yaml"
    stack_file.write_text(yaml.safe_dump(stack(compose_config(env)), sort_keys=False))
    docker("stack", "deploy", "-c", str(stack_file), STACK)
    try:
        s = wait_for(lambda: (s := status(port)) and s["clock"]["t"] > 5 and len(s["hosts"]) == 3 and s, 600,
                     "the run under way on 3 vehicle agents")
        assert s["rsus"] == 16 and set(s["vehicles"].values()) == set(s["hosts"])
        code, accepted = http(port, "/api/v1/twin/trigger", {"t_dt_s": 20, "reason": "swarm test"}, token=token)
        assert code == 202, accepted
        job = wait_for(lambda: (j := http(port, f"/api/v1/twin/jobs/{accepted['job_id']}")[1]).get("state") in
                       ("synced", "failed") and j, 300, "the REST job to sync")
        assert job["state"] == "synced" and job["synced_agents"] > 10, job
        for replicas in (5, 2):
            docker("service", "scale", f"{STACK}_vehicle_agent={replicas}", "--detach")
            s = wait_for(lambda n=replicas: (s := status(port)) and len(s["hosts"]) == n
                         and len(set(s["vehicles"].values())) == n and s, 300, f"vehicles on {replicas} agents")
        if s["agent_states"]["lost"] or s["agent_states"]["restored_from_backup"]:  # not all handed back: why
            logs = subprocess.run(["docker", "service", "logs", "--raw", f"{STACK}_pt_simulator"], capture_output=True,
                                  text=True, timeout=60)  # the services log to stderr
            logs = (logs.stdout + logs.stderr).splitlines()
            pytest.fail(f"agent states not all handed back: {s['agent_states']}; the PT's warnings:\n"
                        + "\n".join(line for line in logs if "WARNING" in line)[-6000:])
        assert s["ledger"]["failed"] == 0 and s["ledger"]["unaccounted"] == 0
    finally:
        docker("stack", "rm", STACK, check=False)
        wait_for(lambda: not any(v for k, v in left_of_the_stack().items() if k != "volumes"), 180,
                 "the stack's containers, services, networks and secrets gone")
        for volume in left_of_the_stack()["volumes"]:  # stack rm keeps volumes (the results): removed here
            docker("volume", "rm", volume, check=False)
    assert left_of_the_stack() == {kind: [] for kind in ("services", "containers", "networks", "secrets", "volumes")}
