"""services/rsu_server/service.py: its settings (the queue itself is the core's ServerQueue: tests/core/test_servers.py;
the process on the bus: tests/services/test_stack.py)."""

from __future__ import annotations

import pytest

from services.rsu_server.service import RsuSettings


def test_settings_name_one_rsu_or_all_of_them() -> None:
    one = RsuSettings.parse(["--server", "3", "--deployment", "d1"])
    assert one.server == 3 and one.deployment == "d1" and one.child_stop_s > 0
    assert RsuSettings.parse(["--all"]).server is None
    with pytest.raises(SystemExit):
        RsuSettings.parse([])  # one of --server / --all is required
    with pytest.raises(SystemExit):
        RsuSettings.parse(["--server", "1", "--all"])
