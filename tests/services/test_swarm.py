"""services/swarm.py: compose's resolved configuration turned into a stack file `docker stack deploy` takes
(tests/deploy/test_swarm.py deploys it)."""

from __future__ import annotations

from pathlib import Path

import yaml

from services.swarm import NOT_IN_SWARM, PLACEMENT, stack

ROOT = Path(__file__).resolve().parents[2]


def test_every_compose_service_has_a_place_in_the_swarm() -> None:
    assert set(yaml.safe_load((ROOT / "compose.yaml").read_text())["services"]) == set(PLACEMENT)


def test_a_compose_service_becomes_a_placed_swarm_service_with_limits_a_restart_policy_and_host_ports() -> None:
    config = {"name": "twinloop", "networks": {"default": {"name": "twinloop_default"}},
              "services": {"orchestrator": {
                  "image": "twinloop/core:0.1.0", "restart": "on-failure", "mem_limit": "3221225472",
                  "pids_limit": 2048, "security_opt": ["no-new-privileges:true"], "pull_policy": "never",
                  "depends_on": {"pt_simulator": {"condition": "service_healthy"}}, "networks": {"default": None},
                  "entrypoint": None, "cap_drop": ["ALL"], "read_only": True, "tmpfs": ["/tmp"],
                  "ports": [{"mode": "ingress", "host_ip": "127.0.0.1", "target": 8080, "published": "8080",
                             "protocol": "tcp"}],
                  "volumes": [{"type": "volume", "source": "results", "target": "/results", "volume": {}}],
                  "deploy": {"replicas": 1, "resources": {}, "placement": {}},
                  "secrets": [{"source": "rest_token", "target": "/run/secrets/rest_token"}]}},
              "secrets": {"rest_token": {"name": "twinloop_rest_token", "file": "/abs/secrets/rest_token"}},
              "volumes": {"results": {"name": "twinloop_results"}}}
    out = stack(config)
    svc = out["services"]["orchestrator"]
    assert not set(svc) & set(NOT_IN_SWARM) and "entrypoint" not in svc
    assert svc["deploy"] == {"replicas": 1, "placement": {"constraints": ["node.labels.twinloop.twin == true"]},
                             "endpoint_mode": "dnsrr",
                             "restart_policy": {"condition": "on-failure"},
                             "resources": {"limits": {"memory": "3221225472"}}}
    assert svc["ports"] == [{"target": 8080, "published": 8080, "protocol": "tcp", "mode": "host"}]
    assert svc["volumes"] == [{"type": "volume", "source": "results", "target": "/results"},
                              {"type": "tmpfs", "target": "/tmp"}] and "tmpfs" not in svc  # Swarm ignores tmpfs:
    assert svc["cap_drop"] == ["ALL"] and svc["read_only"] is True and svc["secrets"] == config["services"][
        "orchestrator"]["secrets"]
    # the stack names its secrets and volumes itself (<stack>_<name>); no project name, no network of compose's
    assert out["secrets"] == {"rest_token": {"file": "/abs/secrets/rest_token"}} and out["volumes"] == {"results": {}}
    assert set(out) == {"version", "services", "secrets", "volumes"}
