"""services/bench.py: `zenoh_floor` on a small scale (real router, real echo processes, none left behind), and
how `fleet_realtime` finds its steady window (every agent learning), how `soak` names the processes it samples,
and the two compose projects of `sites` (TwoSites)."""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

import pytest
import yaml

from services.bench import (
    EDGE_ROUTER_NAME,
    TwoSites,
    _rss_mb,
    _steady_window,
    all_learning_by,
    bench_zenoh_floor,
)


@pytest.mark.slow
def test_zenoh_floor_measures_both_legs_and_stops_its_processes() -> None:
    out = bench_zenoh_floor(rounds=40, processes=5, cadence_ms=1.0)
    assert out["name"] == "zenoh_floor" and out["rounds"] == 40
    for leg in ("leg1_2x1kB", "leg2_3x100B"):
        assert 0 < out[f"{leg}_ms_median"] <= out[f"{leg}_ms_p99"]
    # both legs are timed back to back in one round, so their sum is the round's time
    assert out["both_legs_ms_median"] >= max(out["leg1_2x1kB_ms_median"], out["leg2_3x100B_ms_median"])
    ps = subprocess.run(["ps", "-eww", "-o", "args"], capture_output=True, text=True).stdout
    assert "services.echo" not in ps


def test_all_learning_by_is_the_quantile_of_the_last_vehicles_learning_starts() -> None:
    data = {"phases": [{"arrival_mean_s": 8.0}], "tasks": {"first_task_mean_s": 4.0}, "agent": {"learning_starts": 1}}
    # one task each: the last of n exponential first tasks; its q-quantile is -mean * ln(1 - q ** (1 / n))
    exact = -4.0 * math.log(1 - 0.9 ** (1 / 50))
    assert all_learning_by(data, 50, quantile=0.9, draws=4000) == pytest.approx(exact, rel=0.05)
    data["agent"]["learning_starts"] = 32
    by = [all_learning_by(data, n) for n in (10, 100, 1000)]
    assert 4.0 + 31 * 8.0 < by[0] < by[1] < by[2]  # past the mean of the 32nd task, later for a larger fleet


def test_the_steady_window_starts_when_every_vehicle_learns() -> None:
    cols = ["tick", "tasks", "decide_ms", "offload_ms", "outcome_ms", "learners", "behind_ms"]
    rows = [[1, 2, 1, 1, 1, 0, 0.0], [4, 3, 2, 2, 2, 2, 5.0], [6, 1, 9, 9, 9, 3, 0.0], [8, 2, 3, 3, 3, 3, 7.0]]
    out = _steady_window({"columns": cols, "rows": rows, "step_s": 0.5, "sim_s": 5.0}, 3)
    assert (out["all_learning_at_s"], out["steady_s"], out["steady_late_ticks"]) == (3.0, 2.0, 1)
    assert out["steady_tasks_per_s"] == 1.5 and out["steady_tick_ms_median"] == 18.0
    assert _steady_window({"columns": cols, "rows": rows, "step_s": 0.5, "sim_s": 5.0}, 4)["all_learning_at_s"] is None


def test_soak_names_each_process_of_its_deployment_by_service(monkeypatch: pytest.MonkeyPatch) -> None:
    ps = "\n".join([
        " 11 204800 /v/python -m services.pt_simulator --zenoh tcp/x --deployment soak-1 --scenario s.yaml",
        " 12 102400 /v/python -m services.rsu_server --zenoh tcp/x --deployment soak-1 --all",
        " 13  81920 /v/python -m services.rsu_server --zenoh tcp/x --deployment soak-1 --log INFO --server 3",
        " 14 512000 /v/python -m services.vehicle_agent --zenoh tcp/x --deployment soak-1 --host-id host1",
        " 15 409600 /v/python -m services.digital_twin --zenoh tcp/x --deployment soak-1",
        " 16 999999 /v/python -m services.pt_simulator --zenoh tcp/x --deployment other",
        " 17   1024 ps -eww -o pid=,rss=,args= --deployment soak-1",
    ])  # fmt: skip
    monkeypatch.setattr(subprocess, "run", lambda *a, **k: subprocess.CompletedProcess(a, 0, ps, ""))
    assert _rss_mb("soak-1") == {"pt": 200.0, "rsu-supervisor": 100.0, "rsu3": 80.0, "host1": 500.0, "twin": 400.0}


def test_two_sites_share_only_their_routers_link_and_the_twins_site_links_to_the_edge(tmp_path: Path) -> None:
    """TwoSites' compose projects as `docker compose config` resolves them (no engine needed)."""
    sites = TwoSites(TwoSites.write_secrets(tmp_path / "secrets"), {"TWINLOOP_METHOD": "online"}, "tlunit")
    edge, twin = (yaml.safe_load(sites.compose(site, "config")) for site in (sites.edge, sites.twin))
    for config in (edge, twin):
        on_link = {name for name, svc in config["services"].items() if "link" in (svc.get("networks") or {})}
        assert on_link == {"router"} and config["networks"]["link"] == {"name": "tlunitlink", "external": True}
    assert edge["services"]["router"]["networks"]["link"]["aliases"] == [EDGE_ROUTER_NAME]
    router = twin["services"]["router"]["command"]
    assert router[router.index("-e") + 1] == f"tls/{EDGE_ROUTER_NAME}:7447"
    orchestrator = twin["services"]["orchestrator"]
    assert orchestrator["environment"]["TWINLOOP_PT_LOST_AFTER_S"] == "3600"  # a cut link is not a lost PT
    assert set(orchestrator["depends_on"]) == {"digital_twin"}  # the PT and the RSUs are at the edge
    names = subprocess.run(["openssl", "x509", "-in", str(tmp_path / "secrets/zenoh/router.pem"), "-noout", "-ext",
                            "subjectAltName"], capture_output=True, text=True, check=True).stdout
    assert f"DNS:{EDGE_ROUTER_NAME}" in names  # the twin's router verifies the edge's by that name
    alone = TwoSites(tmp_path / "secrets", {}, "tlunit1", linked=False)
    assert alone.projects == ["tlunit1edge"] and "link" not in yaml.safe_load(alone.compose(alone.edge, "config"))["networks"]
