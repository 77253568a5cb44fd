"""Static checks of the container build inputs (fast, no Docker needed): the images' pins agree with
pyproject.toml, and compose.yaml has the shape the user asked for."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]


def pins(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, version = line.split("==")
            out[re.sub(r"[-_.]+", "-", name).lower()] = version.strip()
    return out


def test_image_pins_match_pyproject() -> None:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    core, agent = pins(ROOT / "docker/requirements-core.txt"), pins(ROOT / "docker/requirements-agent.txt")
    for dep in deps:
        name, version = dep.split("==")
        name = re.sub(r"[-_.]+", "-", name).lower()
        where = agent if name == "torch" else core
        assert where.get(name) == version, f"{name}: pyproject.toml pins {version}, the image {where.get(name)}"
    assert "torch" not in core  # the core image stays torch-free
    assert not [n for n in agent if n.startswith(("nvidia-", "triton"))]  # torch's own metadata pins those


def test_compose_file_shape() -> None:
    spec = yaml.safe_load((ROOT / "compose.yaml").read_text())
    services = spec["services"]
    assert set(services) == {"router", "pt_simulator", "rsu_server", "vehicle_agent", "digital_twin", "orchestrator"}
    assert any(p.endswith(":8080") for p in services["orchestrator"]["ports"])
    for name, svc in services.items():
        if name != "router":
            assert svc["environment"]["TWINLOOP_ZENOH"] == "tls/router:7447", name  # explicit endpoint, TLS
            assert svc["environment"]["TWINLOOP_ZENOH_CA_FILE"] == "/run/secrets/zenoh_ca", name
            assert svc["healthcheck"]["test"], name
            assert svc["image"].startswith(("twinloop/core:", "twinloop/agent:")), name
    assert services["vehicle_agent"]["image"].startswith("twinloop/agent:")
    assert services["digital_twin"]["image"].startswith("twinloop/agent:")
    assert "results" in spec["volumes"]
    pt = services["pt_simulator"]  # a PT that dies resumes from its checkpoint, kept on a volume of its own
    assert "pt-checkpoint" in spec["volumes"] and "pt-checkpoint:/var/lib/twinloop/pt" in pt["volumes"]
    assert "--checkpoint-dir=/var/lib/twinloop/pt" in pt["command"] and pt["restart"] == "on-failure"
    for name, svc in services.items():  # every container hardened, whatever it runs
        assert svc["cap_drop"] == ["ALL"] and svc["security_opt"] == ["no-new-privileges:true"], name
        assert svc["read_only"] is True and "/tmp" in svc["tmpfs"] and svc["pids_limit"] > 0, name
        assert svc["mem_limit"] and svc["logging"]["options"]["max-size"], name
    assert services["orchestrator"]["secrets"][:3] == ["rest_token", "zenoh_orchestrator", "zenoh_ca"]
    assert "rest_token" in spec["secrets"]
    for name, svc in services.items():  # every service on the bus authenticates with its own role's password
        if name == "router":
            assert svc["command"][:2] == ["-c", "/run/secrets/zenoh_router.json5"]
            assert svc["secrets"] == [{"source": "zenoh_router", "target": "zenoh_router.json5"}, "zenoh_users",
                                      "zenoh_router_key", "zenoh_router_cert", "zenoh_ca"]  # it checks clients too
            continue
        role = {"pt_simulator": "pt", "rsu_server": "rsu", "vehicle_agent": "host", "digital_twin": "twin"}.get(name, name)
        assert svc["environment"]["TWINLOOP_ZENOH_USER"] == role, name
        assert svc["environment"]["TWINLOOP_ZENOH_PASSWORD_FILE"] == f"/run/secrets/zenoh_{role}", name
        assert f"zenoh_{role}" in svc["secrets"] and f"zenoh_{role}" in spec["secrets"], name
        assert "zenoh_ca" in svc["secrets"], name
        # mutual TLS: its role's certificate, under the names the shared environment gives
        assert {"source": f"zenoh_{role}_key", "target": "zenoh_key"} in svc["secrets"], name
        assert {"source": f"zenoh_{role}_cert", "target": "zenoh_cert"} in svc["secrets"], name
        assert {f"zenoh_{role}_key", f"zenoh_{role}_cert"} <= set(spec["secrets"]), name
        assert svc["environment"]["TWINLOOP_ZENOH_KEY_FILE"] == "/run/secrets/zenoh_key", name
        assert svc["environment"]["TWINLOOP_ZENOH_CERT_FILE"] == "/run/secrets/zenoh_cert", name
    assert services["orchestrator"]["environment"]["TWINLOOP_REST_TOKEN_FILE"] == "/run/secrets/rest_token"
    assert services["router"]["command"][-2:] == ["--rest-http-port", "none"]


def test_the_core_images_services_start_without_torch() -> None:
    """The core image has no torch: every service compose runs on it must import without it (a core module that
    pulled in twinloop.agent once made the PT container crash-loop)."""
    import subprocess
    import sys

    spec = yaml.safe_load((ROOT / "compose.yaml").read_text())["services"]
    modules = sorted(svc["command"][0] for svc in spec.values()
                     if svc["image"].startswith("twinloop/core:") and svc["command"][0].startswith("services."))
    assert {"services.pt_simulator", "services.rsu_server", "services.orchestrator"} <= set(modules)
    code = "import sys; sys.modules['torch'] = None\n" + "".join(f"import {m}.service\n" for m in modules)
    # ... and the PT checks every policy's states: each registered class answers without torch
    code += ("from twinloop.policies import load_policy, policy_names\nfrom twinloop.scenario import load_scenario\n"
             "sc = load_scenario('reference')\nprint([load_policy(n).signature(sc) for n in policy_names()])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
