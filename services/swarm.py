"""`python -m services.swarm OUT.yaml`: the compose deployment as a Docker Swarm stack file, derived from compose.yaml
(`docker compose config`, so the two never drift apart), for `docker stack deploy -c OUT.yaml NAME`.

What changes for Swarm: prebuilt images only (`build`, `pull_policy` dropped; `make images` on every node, or a
registry); no `depends_on` (every service retries its router and the PT, and `restart_policy` restarts what gave
up); `restart`, `mem_limit` become `deploy.restart_policy` and `deploy.resources.limits`; published ports bind the
node itself (`mode: host`: no routing mesh needed, one router and one orchestrator per node) and names resolve
to the containers (`endpoint_mode: dnsrr`: no virtual IPs); each service is
placed by node label: the edge site (`twinloop.edge=true`: the router, the PT, the RSUs, the vehicle agents) and
the twin's node (`twinloop.twin=true`: the twin, the orchestrator). Two labels, not one `twinloop.role`, so that
one node can carry both roles. Dropped because Swarm services on a 20.10 engine cannot set them: `pids_limit`,
`security_opt` (no-new-privileges); kept: capabilities dropped, read-only root, /tmp as a tmpfs mount (Swarm
ignores `tmpfs:`), log rotation, health checks, secrets (file-based, as compose's).
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
STACK_VERSION = "3.9"
PLACEMENT = {"router": "edge", "pt_simulator": "edge", "rsu_server": "edge", "vehicle_agent": "edge",
             "digital_twin": "twin", "orchestrator": "twin"}
NOT_IN_SWARM = ("build", "pull_policy", "depends_on", "restart", "mem_limit", "pids_limit", "security_opt",
                "networks", "container_name")


def compose_config(env: dict[str, str] | None = None) -> dict:
    """compose.yaml resolved: anchors merged, variables substituted, paths absolute."""
    out = subprocess.run(["docker", "compose", "config", "--format", "json"], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True, timeout=60)
    return json.loads(out.stdout)


def service(name: str, svc: dict) -> dict:
    """One compose service as a Swarm service."""
    out = {k: v for k, v in svc.items() if k not in NOT_IN_SWARM and v is not None}
    deploy = {k: v for k, v in svc.get("deploy", {}).items() if v not in ({}, None)}
    deploy["placement"] = {"constraints": [f"node.labels.twinloop.{PLACEMENT[name]} == true"]}
    deploy["endpoint_mode"] = "dnsrr"  # a service's name resolves to its containers: no virtual IP (IPVS) needed
    if svc.get("restart") == "on-failure":
        deploy["restart_policy"] = {"condition": "on-failure"}
    if "mem_limit" in svc:
        deploy["resources"] = {"limits": {"memory": str(svc["mem_limit"])}}
    out["deploy"] = deploy
    if "ports" in svc:
        out["ports"] = [{"target": p["target"], "published": int(p["published"]), "protocol": p.get("protocol", "tcp"),
                         "mode": "host"} for p in svc["ports"]]
    # Swarm drops `tmpfs:` (the scratch of a read-only root): a tmpfs mount does the same
    out.pop("tmpfs", None)
    volumes = [{k: v for k, v in vol.items() if k not in ("bind", "volume")} for vol in svc.get("volumes", [])]
    volumes += [{"type": "tmpfs", "target": target} for target in svc.get("tmpfs", [])]
    if volumes:
        out["volumes"] = volumes
    return out


def stack(config: dict) -> dict:
    """The whole stack file: services, and the secrets and volumes named by the stack (no project names)."""
    return {"version": STACK_VERSION,
            "services": {name: service(name, svc) for name, svc in config["services"].items()},
            "secrets": {name: {"file": s["file"]} for name, s in config.get("secrets", {}).items()},
            "volumes": {name: {} for name in config.get("volumes", {})}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="services.swarm", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="the stack file to write")
    args = p.parse_args(argv)
    args.out.write_text(yaml.safe_dump(stack(compose_config()), sort_keys=False))
    print(f"wrote {args.out}: docker stack deploy -c {args.out} twinloop")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
