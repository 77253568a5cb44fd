"""Write a deployment's Zenoh credentials, certificates and its router's configuration (`make secrets` runs this).

In `DIR/zenoh/`: one password file per role (proto.acl.ROLES; each service reads its own as a compose secret,
TWINLOOP_ZENOH_PASSWORD_FILE), `rsu-passwords` with each RSU identity's (`rsu<j>:<password>`, which the RSUs'
supervisor hands out, one to each RSU process) and one for a linked site's router (`router`,
proto.acl.LINK), `users.txt` (the router's `user:password` dictionary), the local certificate authority's certificate (`ca.pem`; its key is
`DIR/zenoh-ca/ca.key`, outside the folder the sites share, so that it stays on the machine that issues the
certificates), the router's TLS key and certificate (`router.key`, `router.pem`: names `router`, `localhost`,
`127.0.0.1` and any `--router-name`; it serves the site's clients and opens links to other sites' routers) and
one client certificate per role, all made with the openssl command, and the router's whole configuration (TLS
only, on every interface inside the compose network, authentication, the access rules of proto.acl for every
deployment, the message size bound, and what it shows a router it links to) once per site: `router.json5` for
the edge (compose.yaml; a linked router may send what the twin's site's roles may) and `router-twin-site.json5`
for the twin's site (compose.twin-site.yaml; a linked router may send what the edge's roles may). Sites that
link share `DIR/zenoh` (copy it, and the REST token, to the other site; never `DIR/zenoh-ca`). What exists is
kept, so running it again changes nothing (the router's certificate is issued again when its names change);
delete `DIR/zenoh` and `DIR/zenoh-ca` and run it again to rotate everything (then `docker compose up -d`
again).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import subprocess
from pathlib import Path

from proto.acl import IDENTITIES, LINK, ROLES, router_access_control
from services.common import RouterSecurity, RouterTls, router_config

SECRETS_MOUNT = "/run/secrets"  # where compose mounts its secrets in a container
LISTEN = "tls/0.0.0.0:7447"
ROUTER_NAMES = ("router", "localhost", "127.0.0.1")  # compose's service name, and the port published on the host
ROUTER_CONFIGS = {"router.json5": "twin", "router-twin-site.json5": "edge"}  # each site's: the site it links to
CERT_DAYS = "3650"
CONTAINER_UID = 10001  # the images' unprivileged user (docker/Dockerfile: useradd --uid)
RSU_PASSWORDS = "rsu-passwords"  # every RSU identity's `rsu<j>:<password>`, read by the RSUs' supervisor


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, text=True)


def _issue(out: Path, ca_key: Path, name: str, names: str, usage: str) -> None:
    """name.key and name.pem, a P-256 certificate with common name `name` from the local authority."""
    (out / f"{name}.ext").write_text(f"subjectAltName={names}\nbasicConstraints=CA:FALSE\n"
                                     f"keyUsage=digitalSignature\nextendedKeyUsage={usage}\n")
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout",
             str(out / f"{name}.key"), "-out", str(out / f"{name}.csr"), "-subj", f"/CN={name}")
    _openssl("x509", "-req", "-in", str(out / f"{name}.csr"), "-CA", str(out / "ca.pem"), "-CAkey", str(ca_key),
             "-CAcreateserial", "-out", str(out / f"{name}.pem"), "-days", CERT_DAYS, "-extfile", str(out / f"{name}.ext"))
    for leftover in (f"{name}.csr", f"{name}.ext", "ca.srl"):
        (out / leftover).unlink(missing_ok=True)


def _subject_names(names: tuple[str, ...]) -> str:
    return ",".join(f"IP:{n}" if n.replace(".", "").isdigit() or ":" in n else f"DNS:{n}" for n in names)


def write_certificates(out: Path, router_names: tuple[str, ...] = ()) -> None:
    """A local certificate authority (its key in the sibling folder `zenoh-ca`), the router's certificate (server
    and client: it also opens links to other sites' routers) with `router_names` besides ROUTER_NAMES, and one
    client certificate per role (common name: the role; mutual TLS) from it (P-256 keys), unless they exist."""
    ca_dir = out.parent / "zenoh-ca"
    ca_dir.mkdir(exist_ok=True)
    ca_dir.chmod(0o700)
    ca_key = ca_dir / "ca.key"
    if (out / "ca.key").exists() and not ca_key.exists():  # a folder written before the key moved out of it
        (out / "ca.key").rename(ca_key)
    (out / "ca.key").unlink(missing_ok=True)
    if not (out / "ca.pem").exists() or not ca_key.exists():
        _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout",
                 str(ca_key), "-out", str(out / "ca.pem"), "-days", CERT_DAYS, "-subj", "/CN=twinloop-ca")
        for name in ("router", *ROLES):  # a new authority: every certificate must come from it
            (out / f"{name}.pem").unlink(missing_ok=True)
    names = _subject_names(tuple(dict.fromkeys((*ROUTER_NAMES, *router_names))))
    issued = out / "router.names"  # the names router.pem was issued for
    if not (out / "router.pem").exists() or not issued.exists() or issued.read_text().strip() != names:
        _issue(out, ca_key, "router", names, "serverAuth,clientAuth")
        issued.write_text(names + "\n")
    for role in ROLES:
        if not (out / f"{role}.pem").exists():
            _issue(out, ca_key, role, f"DNS:{role}", "clientAuth")
    ca_key.chmod(0o600)


def write_credentials(directory: Path, router_names: tuple[str, ...] = ()) -> Path:
    """Create what is missing in directory/zenoh; returns that folder."""
    out = directory / "zenoh"
    out.mkdir(parents=True, exist_ok=True)
    out.chmod(0o700)
    passwords = {}
    for user in (*ROLES, LINK):
        path = out / user
        if not path.exists():
            path.write_text(secrets.token_urlsafe(32) + "\n")
        passwords[user] = path.read_text().strip()
    rsus = out / RSU_PASSWORDS  # each RSU's own (`rsu<j>:<password>`), for their supervisor to hand out
    kept = dict(line.split(":", 1) for line in rsus.read_text().split() if ":" in line) if rsus.exists() else {}
    for user in IDENTITIES:
        if user not in ROLES:
            passwords[user] = kept.get(user) or secrets.token_urlsafe(32)
    rsus.write_text("".join(f"{user}:{passwords[user]}\n" for user in IDENTITIES if user not in ROLES))
    (out / "users.txt").write_text("".join(f"{user}:{passwords[user]}\n" for user in (*IDENTITIES, LINK)))
    write_certificates(out, router_names)
    tls = RouterTls(f"{SECRETS_MOUNT}/zenoh_router_key", f"{SECRETS_MOUNT}/zenoh_router_cert", f"{SECRETS_MOUNT}/zenoh_ca")
    for name, linked_site in ROUTER_CONFIGS.items():
        security = RouterSecurity(f"{SECRETS_MOUNT}/zenoh_users",
                                  router_access_control("*", certificates=True, linked_site=linked_site), tls=tls,
                                  link_password=passwords[LINK])
        (out / name).write_text(json.dumps(router_config([LISTEN], security), indent=1) + "\n")
    for path in [*sorted(out.iterdir()), directory / "rest_token"]:
        if path.is_file():
            for_containers(path)
    return out


def for_containers(path: Path) -> None:
    """A secret that a container reads through compose's bind mount, which keeps the host file's owner and mode
    (compose ignores a file secret's uid, gid and mode: docker/compose#9648). Written by root (CI, a server):
    0600, owned by the images' user (CONTAINER_UID), so that nobody else on the host or in a container reads it.
    Otherwise it must stay readable by that user: 0644, inside the 0700 folder that keeps the host's other users
    out (`make secrets` says so)."""
    if os.geteuid() == 0:
        os.chown(path, CONTAINER_UID, CONTAINER_UID)
        path.chmod(0o600)
    else:
        path.chmod(0o644)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="services.router.credentials", description=__doc__)
    p.add_argument("directory", type=Path, help="the secrets folder (compose's TWINLOOP_SECRETS_DIR)")
    p.add_argument("--router-name", action="append", metavar="NAME",
                   default=[n for n in os.environ.get("TWINLOOP_ROUTER_NAMES", "").split(",") if n.strip()],
                   help="a DNS name or IP address other sites' routers reach this router by (repeatable; env "
                        "TWINLOOP_ROUTER_NAMES, comma-separated)")
    args = p.parse_args(argv)
    out = write_credentials(args.directory, tuple(n.strip() for n in args.router_name))
    print(f"Zenoh credentials for {', '.join((*ROLES, LINK))} and every RSU, certificates and the router's "
          f"configuration in {out}")
    if os.geteuid() != 0:
        print(f"not root: the secrets are mode 0644 (the containers' user {CONTAINER_UID} reads them through "
              f"compose's bind mounts) inside the 0700 folder {out}; run `make secrets` as root for 0600")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
