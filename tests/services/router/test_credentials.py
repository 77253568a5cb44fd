"""services/router/credentials.py: a deployment's Zenoh credentials and router configuration (make secrets)."""

from __future__ import annotations

import json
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
    assert config["mode"] == "router" and config["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    assert config["transport"]["auth"]["usrpwd"] == {"dictionary_file": "/run/secrets/zenoh_users"}
    assert config["access_control"]["default_permission"] == "deny"
    assert main([str(tmp_path)]) == 0  # again: the passwords stay (rotate by deleting the folder)
    assert {role: (out / role).read_text().strip() for role in ROLES} == passwords
