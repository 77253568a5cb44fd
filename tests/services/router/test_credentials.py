"""services/router/credentials.py: a deployment's Zenoh credentials, certificates and router configuration."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

from proto.acl import IDENTITIES, LINK, ROLES, RULES, SITES, family
from services.router.credentials import main, write_credentials


def test_credentials_are_written_once_and_the_router_takes_each_role(tmp_path: Path) -> None:
    assert main([str(tmp_path), "--router-name", "edge.example.org"]) == 0
    out, users = tmp_path / "zenoh", (*ROLES, LINK)
    passwords = {user: (out / user).read_text().strip() for user in users}
    assert len(set(passwords.values())) == len(users) and all(len(p) >= 32 for p in passwords.values())
    rsus = dict(line.split(":", 1) for line in (out / "rsu-passwords").read_text().split())
    assert list(rsus) == [u for u in IDENTITIES if u not in ROLES] and len(set(rsus.values())) == len(rsus)
    every = passwords | rsus  # each RSU its own, none shared with a role
    assert len(set(every.values())) == len(every)
    assert (out / "users.txt").read_text().splitlines() == [f"{u}:{every[u]}" for u in (*IDENTITIES, LINK)]
    assert out.stat().st_mode & 0o777 == 0o700  # only the owner reaches the files
    config = json.loads((out / "router.json5").read_text())
    assert config["mode"] == "router" and config["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    # it checks its clients against the users, and shows a router it links to the link's password
    assert config["transport"]["auth"]["usrpwd"] == {"dictionary_file": "/run/secrets/zenoh_users", "user": LINK,
                                                     "password": passwords[LINK]}
    link = config["transport"]["link"]
    assert link["protocols"] == ["tls"] and link["tls"] == {"listen_private_key": "/run/secrets/zenoh_router_key",
                                                            "listen_certificate": "/run/secrets/zenoh_router_cert",
                                                            "root_ca_certificate": "/run/secrets/zenoh_ca",
                                                            "enable_mtls": True,  # clients need the CA's certificate
                                                            "connect_private_key": "/run/secrets/zenoh_router_key",
                                                            "connect_certificate": "/run/secrets/zenoh_router_cert"}

    def router_certificate() -> str:
        return subprocess.run(["openssl", "x509", "-in", str(out / "router.pem"), "-noout", "-ext",
                               "subjectAltName,extendedKeyUsage"], capture_output=True, text=True, check=True).stdout

    names = router_certificate()
    assert "DNS:router" in names and "IP Address:127.0.0.1" in names  # compose's name, the published port
    assert "DNS:edge.example.org" in names  # another site's router reaches it by this name
    assert "TLS Web Server Authentication" in names and "TLS Web Client Authentication" in names  # it opens links
    for name in ("router", *ROLES):
        assert subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / f"{name}.pem")],
                              capture_output=True).returncode == 0, name
    for role in ROLES:  # a role's certificate names the role: the router's rules need it and the password
        subject = subprocess.run(["openssl", "x509", "-in", str(out / f"{role}.pem"), "-noout", "-subject"],
                                 capture_output=True, text=True, check=True).stdout
        assert subject.strip().endswith(f"CN = {role}"), subject
    # a role's subject needs its certificate; an RSU's identity needs the RSUs' certificate and its own password
    for subject in config["access_control"]["subjects"]:
        user = subject.get("usernames", [LINK])[0]
        assert subject["cert_common_names"] == [user if user in (*ROLES, LINK) else "rsu"], subject
    ca_key = tmp_path / "zenoh-ca" / "ca.key"  # beside the folder the sites share, not in it
    assert not (out / "ca.key").exists() and ca_key.stat().st_mode & 0o777 == 0o600
    assert (tmp_path / "zenoh-ca").stat().st_mode & 0o777 == 0o700
    twin_site = json.loads((out / "router-twin-site.json5").read_text())
    for site, cfg, other in (("edge", config, SITES["twin"]), ("twin", twin_site, SITES["edge"])):
        rules = {r["id"]: r for r in cfg["access_control"]["rules"]}
        linked = [rules[p["rules"][0]] for p in cfg["access_control"]["policies"] if p["subjects"] == [LINK]]
        assert len(linked) == sum(1 for r in RULES if family(r.role) in other) > 0, site  # the other site's roles' rules
        assert not any(k[-3:] == "/**" and k.count("/") == 2 for r in linked for k in r["key_exprs"]), site
    assert config["access_control"]["default_permission"] == "deny"
    key = (out / "router.key").read_bytes()
    assert main([str(tmp_path), "--router-name", "edge.example.org"]) == 0  # again: everything stays
    assert {user: (out / user).read_text().strip() for user in users} == passwords
    assert (out / "router.key").read_bytes() == key
    ca_key.rename(out / "ca.key")  # a folder of before the key moved out: it is moved, nothing is issued again
    assert main([str(tmp_path), "--router-name", "edge.example.org"]) == 0
    assert ca_key.exists() and not (out / "ca.key").exists() and (out / "router.key").read_bytes() == key
    assert main([str(tmp_path), "--router-name", "203.0.113.7"]) == 0  # other names: the router's certificate again
    assert "IP Address:203.0.113.7" in router_certificate() and (out / "router.key").read_bytes() != key
    assert {user: (out / user).read_text().strip() for user in users} == passwords
    assert (out / "rsu-passwords").read_text().split() == [f"{u}:{p}" for u, p in rsus.items()]  # kept too
    assert sorted(p.name for p in out.iterdir()) == sorted([*users, "users.txt", "rsu-passwords", "router.json5",
                                                            "router-twin-site.json5", "ca.pem",
                                                            "router.key", "router.pem", "router.names",
                                                            *(f"{r}.{x}" for r in ROLES for x in ("key", "pem"))])


def test_the_written_router_admits_a_role_only_with_its_password_and_its_certificate(tmp_path: Path) -> None:
    """The router configuration `make secrets` writes, run with its files where compose mounts them: mutual TLS
    (a client without a certificate of the authority is refused) and the rules of a role only for a session with
    both its password and its certificate (the PT's password with a host's certificate is denied the PT's puts)."""
    import threading

    import zenoh

    from services.common import Credentials, open_session
    from services.launcher import free_port

    out = write_credentials(tmp_path)
    mounted = {"zenoh_users": "users.txt", "zenoh_router_key": "router.key", "zenoh_router_cert": "router.pem",
               "zenoh_ca": "ca.pem"}
    text = (out / "router.json5").read_text()
    for secret, name in mounted.items():
        text = text.replace(f"/run/secrets/{secret}", str(out / name))
    config = json.loads(text)
    endpoint = f"tls/localhost:{free_port()}"
    config["listen"]["endpoints"] = [endpoint.replace("localhost", "127.0.0.1")]
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(config)))

    rsu_passwords = dict(line.split(":", 1) for line in (out / "rsu-passwords").read_text().split())

    def credentials(role: str, certificate: str | None) -> Credentials:
        files = (str(out / f"{certificate}.key"), str(out / f"{certificate}.pem")) if certificate else (None, None)
        password = rsu_passwords[role] if role in rsu_passwords else (out / role).read_text().strip()
        return Credentials(role, password, str(out / "ca.pem"), *files)

    try:
        with pytest.raises(RuntimeError, match="cannot reach the Zenoh router"):
            open_session(endpoint, 3, credentials("pt", None))
        listener, pt, mixed = (open_session(endpoint, 10, credentials(role, cert))
                               for role, cert in (("orchestrator", "orchestrator"), ("pt", "pt"), ("pt", "host")))
        heard, got = threading.Event(), []
        listener.declare_subscriber("twinloop/d/pt/fleet", lambda s: (got.append(s.payload.to_bytes()), heard.set()))
        time.sleep(0.5)
        mixed.put("twinloop/d/pt/fleet", b"mixed")
        pt.put("twinloop/d/pt/fleet", b"pt")
        assert heard.wait(10)
        time.sleep(0.5)  # the mixed session's put went first: had the router let it through, it would be here
        assert got == [b"pt"]
        # RSU 3's identity serves RSU 3's keys only: its queryable on RSU 4's is denied, so the PT's query there
        # finds nobody (as a query to a key nobody serves)
        rsu3 = open_session(endpoint, 10, credentials("rsu3", "rsu"))
        for j in (3, 4):
            rsu3.declare_queryable(f"twinloop/d/rsu/{j}/offload", lambda q, j=j: q.reply(q.key_expr, f"rsu{j}"))
        time.sleep(0.5)
        answers = {j: [r.ok.payload.to_bytes() for r in pt.get(f"twinloop/d/rsu/{j}/offload", timeout=3) if r.ok]
                   for j in (3, 4)}
        assert answers == {3: [b"rsu3"], 4: []}
        for session in (listener, pt, mixed, rsu3):
            session.close()
    finally:
        router.close()


def test_every_secret_a_container_reads_is_private_to_the_containers_user(tmp_path: Path) -> None:
    """As root (CI, a server): 0600 and owned by the images' user; otherwise 0644 inside the 0700 folder (compose's
    bind mounts keep the host file's owner and mode, so the containers' user must be able to read it)."""
    import os

    from services.router.credentials import CONTAINER_UID

    (tmp_path / "rest_token").write_text("token\n")
    out = write_credentials(tmp_path)
    files = [*(p for p in out.iterdir() if p.is_file()), tmp_path / "rest_token"]
    assert len(files) > 20
    for path in files:
        st = path.stat()
        if os.geteuid() == 0:
            assert (st.st_mode & 0o777, st.st_uid, st.st_gid) == (0o600, CONTAINER_UID, CONTAINER_UID), path
        else:
            assert st.st_mode & 0o777 == 0o644, path
    assert (tmp_path / "zenoh-ca" / "ca.key").stat().st_mode & 0o777 == 0o600  # never mounted: the operator's
    docker = Path(__file__).resolve().parents[3] / "docker"
    assert f"--uid {CONTAINER_UID} " in (docker / "Dockerfile").read_text()  # the images' user owns the secrets
    assert f"USER {CONTAINER_UID}:{CONTAINER_UID}" in (docker / "router.Dockerfile").read_text()  # zenohd's too
