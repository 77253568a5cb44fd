"""Fixtures shared by the services' tests."""

from __future__ import annotations

import pytest

from services.common import Service, open_router
from services.launcher import free_port


@pytest.fixture()
def pair():
    """A server and a client Service on one embedded Zenoh router (deployment "unit")."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    server, client = Service("server", endpoint, "unit"), Service("client", endpoint, "unit")
    yield server, client
    client.close()
    server.close()
    router.close()


@pytest.fixture()
def trio():
    """As `pair`, with a third Service, "rogue", on the same router (one role's credentials shared by two)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    services = [Service(name, endpoint, "unit") for name in ("server", "rogue", "client")]
    yield services
    for svc in reversed(services):
        svc.close()
    router.close()
