"""Write a deployment's Zenoh credentials and its router's configuration (`make secrets` runs this).

In `DIR/zenoh/`: one password file per role (proto.acl.ROLES; each service reads its own as a compose secret,
TWINLOOP_ZENOH_PASSWORD_FILE), `users.txt` (the router's `user:password` dictionary) and `router.json5` (the
router's whole configuration: listen on every interface inside the compose network, authentication, the access
rules of proto.acl for every deployment, the message size bound). Existing passwords are kept, so running it again
changes nothing; delete `DIR/zenoh` and run it again to rotate them all (then `docker compose up -d` again).
"""

from __future__ import annotations

import argparse
import json
import secrets
from pathlib import Path

from proto.acl import ROLES, router_access_control
from services.common import RouterSecurity, router_config

SECRETS_MOUNT = "/run/secrets"  # where compose mounts its secrets in a container
LISTEN = "tcp/0.0.0.0:7447"


def write_credentials(directory: Path) -> Path:
    """Create what is missing in directory/zenoh; returns that folder."""
    out = directory / "zenoh"
    out.mkdir(parents=True, exist_ok=True)
    out.chmod(0o700)
    passwords = {}
    for role in ROLES:
        path = out / role
        if not path.exists():
            path.write_text(secrets.token_urlsafe(32) + "\n")
        path.chmod(0o644)  # read by the container's unprivileged user; the folder keeps others out
        passwords[role] = path.read_text().strip()
    (out / "users.txt").write_text("".join(f"{role}:{passwords[role]}\n" for role in ROLES))
    security = RouterSecurity(f"{SECRETS_MOUNT}/zenoh_users", router_access_control("*"))
    (out / "router.json5").write_text(json.dumps(router_config([LISTEN], security), indent=1) + "\n")
    for name in ("users.txt", "router.json5"):
        (out / name).chmod(0o644)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="services.router.credentials", description=__doc__)
    p.add_argument("directory", type=Path, help="the secrets folder (compose's TWINLOOP_SECRETS_DIR)")
    out = write_credentials(p.parse_args(argv).directory)
    print(f"Zenoh credentials for {', '.join(ROLES)} and the router's configuration in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
