"""examples/linear-q, installed as a third party would: its agents through `twinloop experiment` (in-process here;
over the services in tests/services/test_stack.py::test_services_equal_inprocess), and its state on the wire."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from proto import decode_agent_blob, encode_agent_blob
from twinloop.policies import AgentStateError, load_policy
from twinloop.scenario import ScenarioError, load_scenario, parse_scenario


def test_twinloop_experiment_runs_the_plugin_in_every_learning_row_and_records_it(linear_q: str,
                                                                                  tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "twinloop", "experiment", "--methods", "online,dt-k1,local-only",
                           "--policy", linear_q, "--time-scale", "0.02", "--out", str(out), "--no-progress"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    meta = json.loads((out / "run.json").read_text())
    rows = {m["name"]: (m["policy"], m["label"]) for m in meta["methods"]}
    assert rows == {"online": ("linear-q", "Online [linear-q]"), "dt-k1": ("linear-q", "DT k=1 (T_DT=500) [linear-q]"),
                    "local-only": ("local-only", "Local only")}
    runs = {r["method"]: r for r in meta["runs"]}
    assert meta["failed_runs"] == [] and runs["dt-k1"]["twin"] and runs["online"]["tasks"] > 100
    assert "Online [linear-q]" in (out / "table.md").read_text()


def test_its_state_travels_as_a_blob_and_a_bad_one_is_refused(linear_q: str) -> None:
    sc = load_scenario("reference").scaled(0.02)
    cls = load_policy(linear_q)
    pol = cls.build(sc, 4)
    pol.add("veh0000", 1)
    state = pol.export_state("veh0000")
    _, _, back = decode_agent_blob(encode_agent_blob("veh0000", 0, state), cls.signature(sc))
    cls.check_state(sc, back)
    np.testing.assert_array_equal(back["w"], state["w"])
    for bad in ({**back, "w": back["w"][:3]}, {**back, "epsilon": 2.0}, {**back, "b": np.full(17, np.nan)}):
        with pytest.raises(AgentStateError):
            pol.add("veh0001", 2, bad)
        assert "veh0001" not in pol


def test_its_hyper_parameters_come_from_the_scenario_and_are_checked(linear_q: str) -> None:
    data = load_scenario("reference").scaled(0.02).model_dump()
    data["policies"] = {linear_q: {"lr": 0.5}}
    assert load_policy(linear_q).build(parse_scenario(data), 1).params.lr == 0.5
    data["policies"] = {linear_q: {"lr": -1.0, "typo": 1}}
    with pytest.raises(ScenarioError, match=r"policies\.linear-q\.lr.*policies\.linear-q\.typo"):
        load_policy(linear_q).build(parse_scenario(data), 1)
