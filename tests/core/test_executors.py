"""twinloop/executors.py: the same grid on the local process pool and on a Ray cluster (two nodes on loopback,
started here): byte-identical outputs, progress on the same bars, Offline after its Online, a failed run retried
once, then reported while the others finish."""

from __future__ import annotations

import csv
import json
import os
import secrets
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import with_plugins

from twinloop import plugins
from twinloop.executors import ExecutorError
from twinloop.experiment import run_experiment

pytestmark = pytest.mark.slow
RAY = str(Path(sys.executable).with_name("ray"))
TESTS = str(Path(__file__).parents[1])


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory: pytest.TempPathFactory):
    """A head and one worker node on loopback, one CPU each, with Ray's token authentication (this session's own
    token: every node and the driver read it from RAY_AUTH_TOKEN_PATH); the tests' helpers importable on both (a
    stand-in engine travels to the workers by reference, as a user's engine plugin would be installed there)."""
    address = f"127.0.0.1:{_free_port()}"
    folder = tmp_path_factory.mktemp("ray")
    token, log = folder / "auth_token", folder / "ray-start.log"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    previous = os.environ.get("RAY_AUTH_TOKEN_PATH")
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)  # the driver: run_experiment in this process
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([TESTS, os.environ.get("PYTHONPATH", "")]),
           "RAY_USAGE_STATS_ENABLED": "0"}
    common = ["--num-cpus=1", "--object-store-memory=1000000000", "--disable-usage-stats"]
    for args in (["--head", "--node-ip-address=127.0.0.1", f"--port={address.split(':')[1]}",
                  "--include-dashboard=false"], [f"--address={address}"]):
        with log.open("w+") as out:  # a file, not a pipe: the daemons it starts keep their output open
            started = subprocess.run([RAY, "start", *args, *common], env=env, stdout=out, stderr=subprocess.STDOUT,
                                     timeout=180)
        assert started.returncode == 0, log.read_text()[-3000:]
    try:
        yield address
    finally:
        subprocess.run([RAY, "stop", "--force"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120)
        if previous is None:
            os.environ.pop("RAY_AUTH_TOKEN_PATH")
        else:
            os.environ["RAY_AUTH_TOKEN_PATH"] = previous


def test_a_grid_on_a_ray_cluster_equals_the_local_run_byte_for_byte(ray_cluster, tmp_path: Path, capfd) -> None:
    """Online and Offline (whose seed-1 run deploys the Online seed-2 run's agents: a Ray dependency, not a
    shared file): tasks.csv and the tables are identical to the local executor's, every run's progress reaches
    the bars, and the checkpoint Offline deployed is in the outputs as locally."""
    grid = dict(scenario="reference", methods="online,offline", seeds=1, time_scale=0.02)
    local = run_experiment(**grid, out_dir=tmp_path / "local", jobs=2, show_progress=False)
    capfd.readouterr()
    ours = run_experiment(**grid, out_dir=tmp_path / "ray", executor="ray", ray_address=ray_cluster)
    bars = capfd.readouterr().err
    for name in ("tasks.csv", "table.md", "table.csv", "checkpoints/online-seed2.msgpack"):
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name
    assert [(r["method"], r["seed"]) for r in ours["runs"]] == [(r["method"], r["seed"]) for r in local["runs"]]
    assert ours["executor"] == "ray" and ours["failed_runs"] == [] == local["failed_runs"]
    for key in ("online/s1", "online/s2", "offline/s1"):  # each bar drawn to its end
        assert any(key in line and "100%" in line for line in bars.replace("\r", "\n").splitlines()), key


def test_a_failed_run_is_retried_once_then_reported_while_the_others_finish(
        ray_cluster, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with_plugins(monkeypatch, plugins.ENGINES, failing="helpers:FAILING_ENGINE")
    meta = run_experiment("reference", "random", 3, tmp_path, time_scale=0.02, show_progress=False,
                          engine="failing", executor="ray", ray_address=ray_cluster)
    assert [(f["method"], f["seed"], f["error"]) for f in meta["failed_runs"]] == \
        [("random", 2, "RuntimeError: seed 2 cannot run here")]
    assert "in failing_run" in meta["failed_runs"][0]["traceback"]
    attempts = {seed: len((tmp_path / "failing" / f"attempts-s{seed}").read_text().splitlines()) for seed in (1, 2, 3)}
    assert attempts == {1: 1, 2: 2, 3: 1}  # the failed one ran twice
    assert [(r["method"], r["seed"]) for r in meta["runs"]] == [("random", 1), ("random", 3)]
    assert json.loads((tmp_path / "run.json").read_text())["failed_runs"] == meta["failed_runs"]
    with (tmp_path / "tasks.csv").open() as fh:
        assert {(r["method"], r["seed"]) for r in csv.DictReader(fh)} == {("random", "1"), ("random", "3")}


def test_an_unreachable_cluster_or_an_unknown_executor_fails_before_anything_is_written(tmp_path: Path) -> None:
    with pytest.raises(ExecutorError, match="cannot reach the Ray cluster"):
        run_experiment("reference", "random", 1, tmp_path / "a", time_scale=0.02, executor="ray",
                       ray_address=f"127.0.0.1:{_free_port()}")
    with pytest.raises(ExecutorError, match="unknown executor 'slurm'"):
        run_experiment("reference", "random", 1, tmp_path / "b", executor="slurm")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
