"""Where .ci/run requires the container tests (TWINLOOP_REQUIRE_DOCKER=1: the machine has a Docker engine),
a run in which none of them passed fails, whatever the reason (skipped, deselected, not collected)."""

from __future__ import annotations

import os

import pytest

_docker_passed = 0


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    global _docker_passed
    if report.when == "call" and report.passed and "docker" in report.keywords:
        _docker_passed += 1


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if os.environ.get("TWINLOOP_REQUIRE_DOCKER") == "1" and _docker_passed == 0 and exitstatus == 0:
        print("\nTWINLOOP_REQUIRE_DOCKER=1 but no container test passed: failing the run")
        session.exitstatus = 1
