"""twinloop.manifest: one run.json schema for every engine."""

import pytest
from pydantic import ValidationError

from twinloop import world
from twinloop.manifest import RANDOM_STREAMS, RunManifest, ServicesRecord, TwinJobRecord, one_run
from twinloop.methods import parse_method
from twinloop.scenario import load_scenario


def test_every_random_stream_of_the_world_is_recorded() -> None:
    streams = {getattr(world, n) for n in dir(world) if n.startswith("STREAM_")}
    assert set(RANDOM_STREAMS["streams"].values()) == streams


def test_one_services_run_has_the_header_of_an_experiment_and_its_services_record() -> None:
    sc = load_scenario("reference").scaled(0.05)
    twin = [TwinJobRecord(job_id="scheduled-1", trigger=0, sim_s=25.0, wall_s=1.5, scenarios=[
        {"name": "base", "factors": {}, "sim_s": 25.0, "wall_s": 1.5, "tasks": 300, "mean_latency_s": None}])]
    services = ServicesRecord(label="DT k=1", jobs=[], detector=None, rejected_payloads={}, ledger={},
                              incomplete=None, replayed_ticks=0, pt=None)
    m = one_run(sc, parse_method("dt-k1"), 3, 0.05, 60.0, 400, [{"kind": "sync", "time_s": 30.0}], twin, services,
                ["tasks.csv", "run.json"])
    again = RunManifest.model_validate_json(m.model_dump_json())
    assert again == m and (m.scenario, m.engine, m.seeds, m.time_scale) == ("reference", "services", [3], 0.05)
    assert [(r.method, r.seed, r.tasks, r.twin) for r in m.runs] == [("dt-k1", 3, 400, twin)]
    assert m.methods[0]["name"] == "dt-k1" and m.commit and m.versions["python"]
    with pytest.raises(ValidationError, match="extra"):  # a field no engine writes is refused where it is written
        RunManifest.model_validate({**m.model_dump(), "jobs": []})
