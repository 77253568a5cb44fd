"""twinloop.lifetime: a child that asked for it dies with its parent, at once."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

PARENT = """
import sys, time
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from twinloop.lifetime import die_with_parent

def sleeper():
    import os
    print(os.getpid(), flush=True)
    time.sleep(120)

if __name__ == "__main__":
    pool = ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=%s)
    pool.submit(sleeper)
    time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
@pytest.mark.parametrize("initializer, dies", [("die_with_parent", True), ("None", False)])
def test_a_pool_worker_dies_with_its_killed_parent_only_when_it_asked(tmp_path, initializer: str, dies: bool) -> None:
    script = tmp_path / "parent.py"
    script.write_text(PARENT % initializer)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=tmp_path,
                              env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    worker = int(parent.stdout.readline())
    try:
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + (5 if dies else 1)  # what dies goes at once; the other is not waited for
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _alive(worker) is not dies
    finally:
        if _alive(worker):
            os.kill(worker, signal.SIGKILL)
