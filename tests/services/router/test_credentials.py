"""services/router/credentials.py: a deployment's Zenoh credentials, certificates and router configuration."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from proto.acl import ROLES
from services.router.credentials import main


def test_credentials_are_written_once_and_the_router_takes_each_role(tmp_path: Path) -> None:
    assert main([str(tmp_path)]) == 0
    out = tmp_path / "zenoh"
    passwords = {role: (out / role).read_text().strip() for role in ROLES}
    assert len(set(passwords.values())) == len(ROLES) and all(len(p) >= 32 for p in passwords.values())
    assert (out / "users.txt").read_text().splitlines() == [f"{r}:{passwords[r]}" for r in ROLES]
    assert out.stat().st_mode & 0o777 == 0o700  # only the owner reaches the files
    config = json.loads((out / "router.json5").read_text())
    assert config["mode"] == "router" and config["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert config["transport"]["auth"]["usrpwd"] == {"dictionary_file": "/run/secrets/zenoh_users"}
    link = config["transport"]["link"]
    assert link["protocols"] == ["tls"] and link["tls"] == {"listen_private_key": "/run/secrets/zenoh_router_key",
                                                            "listen_certificate": "/run/secrets/zenoh_router_cert"}
    names = subprocess.run(["openssl", "x509", "-in", str(out / "router.pem"), "-noout", "-ext", "subjectAltName"],
                           capture_output=True, text=True, check=True).stdout
    assert "DNS:router" in names and "IP Address:127.0.0.1" in names  # compose's name, the published port
    assert subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / "router.pem")],
                          capture_output=True).returncode == 0
    assert (out / "ca.key").stat().st_mode & 0o777 == 0o600
    assert config["access_control"]["default_permission"] == "deny"
    assert main([str(tmp_path)]) == 0  # again: the passwords stay (rotate by deleting the folder)
    assert {role: (out / role).read_text().strip() for role in ROLES} == passwords
    assert sorted(p.name for p in out.iterdir()) == sorted([*ROLES, "users.txt", "router.json5", "ca.pem", "ca.key",
                                                            "router.key", "router.pem"])
