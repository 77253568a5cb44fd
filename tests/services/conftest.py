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
