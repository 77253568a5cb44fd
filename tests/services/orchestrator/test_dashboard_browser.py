"""The dashboard (services/orchestrator/static/) in a real browser: Debian's headless Chromium, driven by Selenium
through Debian's chromium-driver, with every request that would leave the machine sent to a dead proxy, during a
short realtime run of the local stack. Screenshots go to $TWINLOOP_ARTIFACTS (default build/artifacts).

`make setup` installs Chromium where it is missing (apt, as root); outside CI a machine without it skips the
test and says why; in CI it fails."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from helpers import http, manual_stack, status, wait_for

from services.launcher import Stack, free_port
from services.orchestrator.dashboard import view_app
from services.orchestrator.views import JobView
from twinloop import curves, report
from twinloop.experiment import run_experiment
from twinloop.manifest import ServicesRecord, one_run
from twinloop.methods import parse_method
from twinloop.records import RunRecords, TaskRecord
from twinloop.scenario import load_scenario

pytestmark = pytest.mark.slow

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
ARTIFACTS = Path(os.environ.get("TWINLOOP_ARTIFACTS", "build/artifacts"))


def _browser_or_skip() -> None:
    if CHROMIUM and CHROMEDRIVER:
        return
    why = "Chromium and chromium-driver are not installed (`make setup` installs them with apt, as root)"
    if os.environ.get("CI"):
        pytest.fail(why)
    pytest.skip(why)


@pytest.fixture
def browser() -> Iterator:
    _browser_or_skip()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service as DriverService

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1500,1250",
                # nothing but the stack: any request off the loopback goes to a proxy that is not there
                "--proxy-server=http://127.0.0.1:9", "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--disable-default-apps"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    driver = webdriver.Chrome(service=DriverService(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


def _seen(driver) -> dict:
    """What the page says it drew (dashboard.js's window.twinloopDashboard)."""
    return driver.execute_script("return window.twinloopDashboard || {}")


def _requests(driver) -> list[str]:
    """Every URL the browser asked for since the last call (Chrome's performance log)."""
    urls = []
    for entry in driver.get_log("performance"):
        msg = json.loads(entry["message"])["message"]
        if msg["method"] == "Network.requestWillBeSent":
            urls.append(msg["params"]["request"]["url"])
    return urls


def _severe(driver) -> list[dict]:
    return [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def test_the_dashboard_shows_a_live_run_and_triggers_the_twin_in_a_real_browser(tmp_path, browser) -> None:
    """A realtime run (reference at 1/20 length, 3x): the page loads with no console error and no request off the
    machine, the map shows the PT's vehicles, the latency chart gains points with the phase boundaries marked, a
    what-if asked on the page is answered and drawn, the trigger button starts a twin job that reaches `synced`, /docs renders its operations, and the page reconnects
    by itself after the orchestrator is restarted."""
    port, cfg = manual_stack(tmp_path, "it-browser", clock="realtime", speed=3.0, vehicle_hosts=2)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    base = f"http://127.0.0.1:{port}"
    with Stack(cfg) as stack:
        wait_for(lambda: status(port).get("clock", {}).get("t", 0) > 8, 120, "the run to be under way")
        browser.get(base + "/")
        wait_for(lambda: _seen(browser).get("updates", 0) >= 2 and _seen(browser).get("vehicles", 0) > 0, 30,
                 "the page's first updates")
        on_road = len(status(port)["vehicles"])
        drawn = _seen(browser)["vehicles"]
        assert on_road > 20 and abs(drawn - on_road) <= max(3, on_road // 10), (drawn, on_road)  # joining, leaving
        assert _seen(browser)["phaseMarks"] == 3  # the reference's four phases: three boundaries
        points = _seen(browser)["latencyPoints"]
        wait_for(lambda: _seen(browser)["latencyPoints"] > points, 30, "the latency chart to gain points")

        # ask the twin what RSUs 3 and 7 out of service would do over the next 20 simulated s: drawn when answered
        browser.find_element("id", "wi-rsus-out").send_keys("3, 7")
        horizon = browser.find_element("id", "wi-horizon")
        horizon.clear()
        horizon.send_keys("20")
        browser.find_element("id", "whatif").click()
        ended = wait_for(lambda: (w := _seen(browser)["whatif"]) and w["state"] not in ("queued", "running") and w,
                         120, "the what-if to end on the page")
        assert ended["state"] == "answered", browser.find_element("id", "whatif-result").text
        answer = stack.rest(f"/api/v1/whatif/{ended['id']}")
        assert ended["mean"] == answer["current"]["mean"] > 0 and ended["traces"] == 16  # every RSU's load drawn
        assert answer["snapshot_t"] > 8 and "as they are" in browser.find_element("id", "whatif-table").text

        browser.find_element("id", "t-dt").send_keys("10")
        browser.find_element("id", "trigger").click()
        wait_for(lambda: "queued" in browser.find_element("id", "trigger-result").text, 10, "the trigger's answer")
        job = browser.find_element("id", "trigger-result").text.split()[1]
        synced = wait_for(lambda: next((j for j in _seen(browser)["jobs"] if j["id"] == job and j["state"] == "synced"),
                                       None), 120, "the job to sync on the page")
        assert synced["predicted"] > 0  # the twin's prediction of the window after its sync, in the jobs table
        scored = wait_for(lambda: next((j for j in _seen(browser)["jobs"] if j["id"] == job and j["realised"]), None),
                          60, "the prediction's window to pass and be scored on the page")
        assert scored["realised"] > 0
        # realtime: the job is synced once the twin pushed its agents; its sync event follows once the PT has
        # checkpointed the landing (its time), one more bounded call
        wait_for(lambda: {e["kind"] for e in stack.rest("/api/v1/events")} >= {"trigger", "sync"}, 30,
                 "the job's trigger and sync events")
        browser.save_screenshot(str(ARTIFACTS / "dashboard-live.png"))
        urls, severe = _requests(browser), _severe(browser)

        stack.kill("orchestrator")  # the page says so, then picks the stream up again by itself
        wait_for(lambda: "reconnecting" in browser.find_element("id", "connection").text, 30, "the page to notice")
        stack.restart("orchestrator")
        updates = _seen(browser)["updates"]
        wait_for(lambda: _seen(browser)["updates"] > updates + 2, 90, "the page to reconnect")
        assert browser.find_element("id", "connection").text in ("live", "finished")

        browser.get(base + "/docs")
        wait_for(lambda: len(browser.find_elements("css selector", ".opblock")) >= 8, 30, "Swagger UI's operations")
        browser.save_screenshot(str(ARTIFACTS / "docs.png"))
        urls += _requests(browser)
        # the kill cut the page's stream, and while the orchestrator was down its retries were refused: only those
        cut = ("ERR_INCOMPLETE_CHUNKED_ENCODING", "ERR_CONNECTION_REFUSED")
        severe += [e for e in _severe(browser) if not ("/api/v1/dashboard/" in e["message"] and
                                                        any(c in e["message"] for c in cut))]
    offsite = [u for u in urls if not u.startswith((base, "data:", "blob:"))]
    assert urls and not offsite, offsite
    assert not severe, severe


MARKUP = '<img src="x" onerror="window.injected = true">'


def _hostile_run(out: Path) -> None:
    """A finished services run whose label and job error (text from the twin) carry markup."""
    sc = load_scenario("reference")
    label = f"mine {MARKUP}"
    job = JobView(job_id="scheduled-1", source="scheduled", reason="", state="failed", trigger_t=12.0,
                  error=f"twin/train: {MARKUP}")
    run = RunRecords("dt-k1", 1, [TaskRecord(t, "veh0001", i, 1, 1e9, 1e6, 0, 0.5, sc.phase_index(t))
                                  for i, t in enumerate([2.0, 11.0, 31.0])], [])
    services = ServicesRecord(label=label, jobs=[job.model_dump(mode="json")], detector=None, rejected_payloads={},
                              ledger={}, incomplete=None, replayed_ticks=0, pt=None)
    meta = one_run(sc, parse_method("dt-k1"), 1, 1.0, 1.0, 3, [], [], services, report.OUTPUTS)
    report.write_run_outputs(out, [p.name for p in sc.phases], [p.start_s for p in sc.phases[1:]], sc.duration_s,
                             [run], {"dt-k1": label}, meta.model_dump(mode="json"))


@contextmanager
def viewing(out: Path) -> Iterator[int]:
    """`twinloop view` of `out` served on a free port, for the test's duration."""
    import threading

    import uvicorn

    port = free_port()
    server = uvicorn.Server(uvicorn.Config(view_app(out), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        wait_for(lambda: http(port, "/api/v1/dashboard/state")[0] == 200, 30, "the view to serve")
        yield port
    finally:
        server.should_exit = True
        thread.join(timeout=10)


def test_markup_in_a_runs_outputs_is_shown_as_text_and_never_runs(tmp_path, browser) -> None:
    """`twinloop view` of a run directory whose texts carry an <img onerror>: the table cells show it as text."""
    _hostile_run(tmp_path)
    with viewing(tmp_path) as port:
        browser.get(f"http://127.0.0.1:{port}/")
        wait_for(lambda: _seen(browser).get("updates", 0) >= 1, 30, "the page's first update")
        cells = [c.text for c in browser.find_elements("css selector", "#phase-table td, #jobs-table td")]
        assert f"mine {MARKUP}" in cells and f"failed: twin/train: {MARKUP}" in cells
        assert not browser.find_elements("css selector", "td img")
        assert browser.execute_script("return window.injected === undefined")
        assert not browser.find_element("id", "learning-panel").is_displayed()  # no curves.csv: no learning panel


def test_a_learning_runs_loss_curve_is_drawn_with_its_twin_jobs_marked(tmp_path, browser) -> None:
    """`twinloop view` of an in-process DT run: the learning chart draws its agents' TD loss and reward from
    curves.csv, with the twin's triggers and syncs on it."""
    meta = run_experiment("reference", "dt-k1", 1, tmp_path, time_scale=0.05, show_progress=False)
    points = len(curves.read_csv(tmp_path / curves.CSV_FILE)["dt-k1/seed1/physical"]["td_loss"][0])
    with viewing(tmp_path) as port:
        browser.get(f"http://127.0.0.1:{port}/")
        wait_for(lambda: _seen(browser).get("learningPoints", 0) > 0, 30, "the learning chart")
        assert _seen(browser)["learningPoints"] == points > 5
        assert browser.find_element("id", "learning-panel").is_displayed()
        names = browser.execute_script("return document.getElementById('learning-chart').data.map((t) => t.name)")
        assert {"DT k=1 (T_DT=500) TD loss", "DT k=1 (T_DT=500) reward", "twin trigger", "twin sync"} <= set(names)
        assert _severe(browser) == []
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        browser.save_screenshot(str(ARTIFACTS / "dashboard-learning.png"))
    assert [e["kind"] for e in meta["runs"][0]["events"]].count("sync") >= 1
