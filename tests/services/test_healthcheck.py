"""services.healthcheck: the containers' liveness check on the ready file's age."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from services.healthcheck import check


def test_healthy_only_while_the_ready_file_is_fresh(tmp_path: Path) -> None:
    path = tmp_path / "ready"
    assert check(None, 30.0) == (False, "TWINLOOP_READY_FILE is not set")
    assert check(str(path), 30.0)[1].startswith("not serving yet")
    path.write_text("pt 1\n")
    assert check(str(path), 30.0)[0]
    os.utime(path, (time.time() - 31, time.time() - 31))
    ok, why = check(str(path), 30.0)
    assert not ok and why.startswith("stuck: no progress for 31 s")


def test_the_module_exits_1_when_stuck_and_0_when_fresh(tmp_path: Path) -> None:
    path = tmp_path / "ready"
    path.write_text("x\n")
    env = {**os.environ, "TWINLOOP_READY_FILE": str(path), "TWINLOOP_HEALTHY_WITHIN_S": "5"}
    run = lambda: subprocess.run([sys.executable, "-m", "services.healthcheck"], env=env, capture_output=True,  # noqa: E731
                                 text=True, timeout=30)
    assert run().returncode == 0
    os.utime(path, (time.time() - 60, time.time() - 60))
    stuck = run()
    assert stuck.returncode == 1 and "stuck" in stuck.stdout
