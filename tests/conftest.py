"""Where .ci/run requires the container tests (TWINLOOP_REQUIRE_DOCKER=1: the machine has a Docker engine),
a run in which none of them passed fails, whatever the reason (skipped, deselected, not collected). Under
pytest-xdist (`make test`: two workers) every container test runs on one worker, one after another: they share
the Docker engine and the images' tag, and each module brings up one deployment for all of its tests."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

_docker_passed = 0


@pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("docker"):
            item.add_marker(pytest.mark.xdist_group("docker"))


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    global _docker_passed
    if report.when == "call" and report.passed and "docker" in report.keywords:
        _docker_passed += 1


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if hasattr(session.config, "workerinput"):  # an xdist worker: the controller sees every worker's reports
        return
    if os.environ.get("TWINLOOP_REQUIRE_DOCKER") == "1" and _docker_passed == 0 and exitstatus == 0:
        print("\nTWINLOOP_REQUIRE_DOCKER=1 but no container test passed: failing the run")
        session.exitstatus = 1


EXAMPLE_PLUGIN = Path(__file__).resolve().parents[1] / "examples" / "linear-q"


@pytest.fixture(scope="session")
def linear_q_site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """examples/linear-q installed as a third party would (pip, its own pyproject and entry point), into a folder of
    its own: the venv stays as `make setup` left it."""
    site, source = tmp_path_factory.mktemp("linear-q-site"), tmp_path_factory.mktemp("linear-q") / "src"
    shutil.copytree(EXAMPLE_PLUGIN, source)  # a build writes into its source tree: not into the checkout
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                    "--target", str(site), str(source)], check=True, timeout=300, cwd=site)
    return site


@pytest.fixture()
def linear_q(linear_q_site: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """The plug-in policy's name, with its package importable here and in every process this test starts."""
    monkeypatch.syspath_prepend(str(linear_q_site))  # entry points are found on sys.path
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(linear_q_site), os.environ.get("PYTHONPATH")])))
    return "linear-q"
