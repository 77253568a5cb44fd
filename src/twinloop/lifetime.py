"""Processes that die with the process that started them: a run's worker (and its twin) whose experiment is killed
stops at once instead of finishing its run for nobody (Linux's parent-death signal; elsewhere nothing changes)."""

from __future__ import annotations

import os
import signal
import sys

PR_SET_PDEATHSIG = 1  # prctl(2)


def die_with_parent() -> None:
    """This process receives SIGTERM when its parent dies (call it first thing in a child process)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    parent = os.getppid()
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:  # the parent died before the signal was asked for
        os.kill(os.getpid(), signal.SIGTERM)
