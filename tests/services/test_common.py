"""services.common over a real embedded Zenoh router, in one process: typed replies and their failures."""

from __future__ import annotations

import time

import pytest
from helpers import ready, wait_for

from proto import ProtoError, RejectCounter, encode
from proto.messages import Ack
from services.common import UNEXPECTED_REPLIER, BadReply, Rejected, RemoteError, Repliers


def test_a_malformed_reply_is_counted_under_the_repliers_key_and_raised(pair) -> None:
    server, client = pair
    good, bad = server.keys.bench_echo(1), server.keys.bench_echo(2)
    server.serve(good, lambda q: encode(Ack(ok=True)))
    server.serve(bad, lambda q: b"\x93not an Ack")
    ready(server, client)
    assert client.request(good, None, Ack, timeout=10) == [Ack(ok=True)]
    with pytest.raises(BadReply, match="malformed reply") as err:
        client.request(bad, None, Ack, timeout=10)
    assert isinstance(err.value, RemoteError)  # callers treat it as "that service failed"
    assert dict(client.rejects.counts) == {bad: 1}
    # raw replies (reply_type None) are the caller's to check
    assert client.request(bad, None, None, timeout=10) == [b"\x93not an Ack"]


def test_an_error_reply_raises_remote_error_with_its_text(pair) -> None:
    server, client = pair
    key = server.keys.bench_echo(3)

    def fails(q):
        raise ValueError("no such thing")

    def refuses(q):
        raise ProtoError("bad request")

    server.serve(key, fails)
    server.serve(server.keys.bench_echo(4), refuses)
    ready(server, client)
    with pytest.raises(RemoteError, match="no such thing") as err:
        client.request(key, None, Ack, timeout=10)
    assert not isinstance(err.value, Rejected)
    # a request the service refuses as malformed is told apart (the PT stops offering a refused agent state)
    with pytest.raises(Rejected, match="rejected: bad request"):
        client.request(server.keys.bench_echo(4), None, Ack, timeout=10)
    assert not client.rejects.counts and dict(server.rejects.counts) == {server.keys.bench_echo(4): 1}


def test_replies_are_taken_only_from_the_session_that_answers_for_a_name(trio) -> None:
    """Replies only from whom you asked: a host's name is bound to the session that claimed it first; a second
    session claiming it and answering under the same keys (another holder of the host role) is counted and
    dropped, its error replies too (never an abort of the collection); a name nobody claimed goes to the one
    session that alone answers for it, to neither when two do; a wildcard collection takes each reply only from
    the session of the name its key gives."""
    server, rogue, client = trio
    k = client.keys
    decide, outcome, status_all = k.host_decide("h1"), k.host_outcome("h1"), f"{k.root}/rsu/*/status"

    def fails(q):
        raise RuntimeError("forged failure")

    def late_ack(q) -> bytes:  # the rogue's reply arrives first: it is read, counted and dropped
        time.sleep(0.3)
        return encode(Ack(ok=True))

    server.serve(decide, late_ack)
    server.serve(outcome, late_ack)
    server.serve(k.rsu_status(0), lambda q: encode(Ack(ok=True)))
    server.serve(k.host_decide("h2"), lambda q: encode(Ack(ok=True)))
    client.watch_claims("host")
    server.claim("host", "h1")
    ready(server, client)
    server_zid, rogue_zid = str(server.session.info.zid()), str(rogue.session.info.zid())
    wait_for(lambda: client.repliers.bound(k.root) == {k.host("h1"): server_zid}, 10, "h1's claim")

    rogue.serve(f"{k.root}/host/*/decide", lambda q: encode(Ack(ok=False, error="forged")))
    rogue.serve(outcome, fails)
    rogue.serve(k.rsu_status(0), lambda q: encode(Ack(ok=False, error="forged")))
    rogue.claim("host", "h1")
    rogue.token(k.alive("unit", "rogue"))
    client.wait_alive(k.alive_all("unit"), 2, timeout=10)
    rogue_claim = k.claim("host", "h1", rogue_zid)
    wait_for(lambda: client.rejects.counts[rogue_claim] == 1, 10, "the second claim, counted")
    assert client.request(decide, None, Ack, timeout=10, replier=k.host("h1")) == [Ack(ok=True)]
    assert client.request(outcome, None, Ack, timeout=10, replier=k.host("h1")) == [Ack(ok=True)]
    assert client.repliers.bound(k.root) == {k.host("h1"): server_zid}
    assert client.rejects.reasons() == {(rogue_claim, UNEXPECTED_REPLIER): 1, (decide, UNEXPECTED_REPLIER): 1,
                                        (outcome, UNEXPECTED_REPLIER): 1}

    h2 = k.host_decide("h2")  # nobody claims h2 and two sessions answer for it: neither is taken
    assert client.request(h2, None, Ack, timeout=10, replier=k.host("h2")) == [] and client.rejects.counts[h2] == 2

    client.repliers.told({k.rsu(0): server_zid}, f"{k.root}/rsu/")  # as the twin hears it from the PT
    by_key = lambda r: None if r.ok is None else str(r.ok.key_expr).rsplit("/", 1)[0]  # noqa: E731
    assert client.request(status_all, None, Ack, timeout=10, replier=by_key) == [Ack(ok=True)]
    assert client.rejects.counts[status_all] == 1


def test_a_bound_sessions_reply_ends_the_request_though_another_session_holds_the_query(trio) -> None:
    """A second holder of the host role serves host/*/decide and never answers, holding every query open: a
    request to a host whose name is bound returns on that host's reply, not when the query times out (five
    requests of 60 s each would take 300 s)."""
    server, rogue, client = trio
    k = client.keys
    decide = k.host_decide("h1")
    server.serve(decide, lambda q: encode(Ack(ok=True)))
    client.watch_claims("host")
    server.claim("host", "h1")
    ready(server, client)
    wait_for(lambda: client.repliers.bound(k.root) == {k.host("h1"): str(server.session.info.zid())}, 10,
             "h1's claim")
    held: list = []  # the Query objects, kept unanswered: each stays open until its querier's timeout
    rogue.session.declare_queryable(f"{k.root}/host/*/decide", held.append)
    rogue.token(k.alive("unit", "rogue"))
    client.wait_alive(k.alive_all("unit"), 2, timeout=10)
    started = time.monotonic()
    for _ in range(5):
        assert client.request(decide, None, Ack, timeout=60, replier=k.host("h1")) == [Ack(ok=True)]
    assert len(held) == 5 and time.monotonic() - started < 60
    held.clear()


def test_the_oldest_standing_claim_holds_a_name_and_the_next_takes_it_when_it_goes() -> None:
    """A restarted host's new session claims its name while the old session's claim still stands (until its
    lease ends): the new one waits, counted, and takes the name when the old claim goes."""
    repliers = Repliers(RejectCounter("unit"))
    repliers.claimed("claim/old", "host/h1", "a1", True)
    repliers.claimed("claim/new", "host/h1", "b2", True)
    assert repliers.session_of("host/h1") == "a1" and dict(repliers.rejects.counts) == {"claim/new": 1}
    repliers.claimed("claim/old", "host/h1", "a1", False)
    assert repliers.session_of("host/h1") == "b2"
    repliers.claimed("claim/new", "host/h1", "b2", False)
    assert repliers.session_of("host/h1") is None


def test_claims_past_the_bounds_are_counted_and_ignored() -> None:
    """Invented claims keep at most CLAIMED_NAMES_MAX names (from many sessions) and CLAIMS_PER_SESSION_MAX names
    of one session (so one session's flood leaves room for a host that claims its name later); a held name keeps
    at most CLAIMS_PER_NAME_MAX sessions in line; a name already held still changes hands when its claim goes."""
    from services.common import CLAIMED_NAMES_MAX, CLAIMS_PER_NAME_MAX, CLAIMS_PER_SESSION_MAX

    repliers = Repliers(RejectCounter("pt"))
    for i in range(1000):  # one session's flood
        repliers.claimed(f"claim/host/f{i}/flood", f"host/f{i}", "flood", True)
    assert repliers.session_of(f"host/f{CLAIMS_PER_SESSION_MAX - 1}") == "flood"
    assert repliers.session_of(f"host/f{CLAIMS_PER_SESSION_MAX}") is None
    assert repliers.rejects.total() == 1000 - CLAIMS_PER_SESSION_MAX
    repliers.claimed("claim/host/f0/flood", "host/f0", "flood", False)  # one of its names freed: one more may come
    repliers.claimed("claim/host/g/flood", "host/g", "flood", True)
    assert repliers.session_of("host/g") == "flood" and repliers.session_of("host/f0") is None
    repliers = Repliers(RejectCounter("pt"))
    for i in range(CLAIMED_NAMES_MAX + 100):  # many sessions, a name each
        repliers.claimed(f"claim/host/h{i}/z{i}", f"host/h{i}", f"z{i}", True)
    assert repliers.session_of(f"host/h{CLAIMED_NAMES_MAX - 1}") == f"z{CLAIMED_NAMES_MAX - 1}"
    assert repliers.session_of(f"host/h{CLAIMED_NAMES_MAX}") is None and repliers.rejects.total() == 100
    for i in range(CLAIMS_PER_NAME_MAX + 3):
        repliers.claimed(f"claim/host/h0/q{i}", "host/h0", f"q{i}", True)
    assert repliers.rejects.total() == 100 + (CLAIMS_PER_NAME_MAX - 1) + 4  # waiting in line, then refused
    repliers.claimed("claim/host/h0/z0", "host/h0", "z0", False)
    assert repliers.session_of("host/h0") == "q0"
    repliers.claimed("claim/host/h1/z1", "host/h1", "z1", False)  # a name freed: a new one may take its place
    repliers.claimed("claim/host/new/y", "host/new", "y", True)
    assert repliers.session_of("host/new") == "y"


def test_the_ready_file_ages_while_the_worker_is_stuck(monkeypatch, tmp_path) -> None:
    import threading
    import time

    from services import common
    from services.common import Service, open_router
    from services.launcher import free_port

    ready_file = tmp_path / "ready"
    monkeypatch.setenv("TWINLOOP_READY_FILE", str(ready_file))
    monkeypatch.setattr(common, "HEARTBEAT_S", 0.1)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    server, client = Service("server", endpoint, "unit"), Service("client", endpoint, "unit")
    release = threading.Event()
    try:
        server.serve("twinloop/unit/stuck", lambda q: release.wait(30) and b"done")
        server.ready()
        first = ready_file.stat().st_mtime
        time.sleep(1.3)
        assert ready_file.stat().st_mtime > first  # the worker takes heartbeats: refreshed
        call = client.start_request("twinloop/unit/stuck", None, timeout=30)
        time.sleep(0.3)  # the handler now holds the worker
        held_at = ready_file.stat().st_mtime
        time.sleep(1.5)
        assert ready_file.stat().st_mtime == held_at  # stuck: the file ages
        release.set()
        assert client.collect("twinloop/unit/stuck", call, None) == [b"done"]
        time.sleep(1.3)
        assert ready_file.stat().st_mtime > held_at  # progress again
    finally:
        release.set()
        client.close()
        server.close()
        router.close()
    assert not ready_file.exists()  # a closed service is not ready


STALLING_SERVICE = """
import threading
from services.common import Service, open_router
from services.settings import ServiceSettings
endpoint = "tcp/127.0.0.1:%d"
router = open_router(endpoint)
settings = ServiceSettings(zenoh=endpoint, deployment="unit")  # TWINLOOP_STALL_EXIT_S from the environment
server, client = Service.of("server", settings), Service("client", endpoint, "unit")
server.serve("twinloop/unit/stuck", lambda q: threading.Event().wait())  # never returns
server.ready()
client.start_request("twinloop/unit/stuck", None, timeout=60)
threading.Event().wait(60)
"""


def test_a_service_that_makes_no_progress_exits_for_its_restart_policy(tmp_path) -> None:
    import os
    import subprocess
    import sys

    from services.common import STALLED_EXIT_CODE
    from services.launcher import free_port

    env = {**os.environ, "TWINLOOP_STALL_EXIT_S": "1", "TWINLOOP_READY_FILE": str(tmp_path / "ready")}
    proc = subprocess.run([sys.executable, "-c", STALLING_SERVICE % free_port()], env=env, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == STALLED_EXIT_CODE and "no progress for" in proc.stderr


def test_what_the_services_do_not_do_yet_is_refused_before_anything_starts(tmp_path) -> None:
    from services.common import refuse_unsupported
    from services.engine import run_on_services
    from twinloop.methods import parse_method
    from twinloop.scenario import ScenarioError, load_scenario, with_overrides

    clone = with_overrides(load_scenario("reference"), {"vehicles.newcomer_init": "clone"})
    with pytest.raises(ScenarioError, match="newcomer_init=clone runs in-process only"):
        refuse_unsupported(clone)
    with pytest.raises(ScenarioError, match="in-process only"):
        run_on_services("reference", clone, parse_method("online"), 1, 1.0, tmp_path, tmp_path)
    assert list(tmp_path.iterdir()) == []  # no stack was started
    refuse_unsupported(load_scenario("reference"))  # the default: nothing to refuse


def test_json_log_lines_carry_the_service_the_run_and_the_ids_that_apply(monkeypatch) -> None:
    import json
    import logging

    from services import common

    monkeypatch.setattr(common, "LOG_CONTEXT", {})
    common.set_log_context(run_id="run-7")
    fmt = common.JsonLogFormatter("pt")
    record = logging.LogRecord("twinloop.pt", logging.WARNING, __file__, 1, "host %s is gone: %s restarts",
                               ("host1", "veh0003"), None)
    record.host, record.vid = "host1", "veh0003"
    line = json.loads(fmt.format(record))
    assert line["time"].endswith("+00:00") and line["message"] == "host host1 is gone: veh0003 restarts"
    assert {k: line[k] for k in ("level", "service", "run_id", "logger", "host", "vid")} == {
        "level": "WARNING", "service": "pt", "run_id": "run-7", "logger": "twinloop.pt", "host": "host1",
        "vid": "veh0003"}
    assert "rsu" not in line and "job" not in line  # only the ids that apply
    with pytest.raises(ValueError, match="log format 'xml'"):
        common.setup_logging("INFO", "pt", "xml")


def test_every_session_bounds_a_zenoh_message_to_the_largest_payload_a_key_carries() -> None:
    """Zenoh's own default is 1 GiB a message; here it is an agent's whole state and its envelope."""
    from proto.codec import AGENT_BLOB_BYTES
    from services.common import MAX_WIRE_BYTES, zenoh_config

    assert AGENT_BLOB_BYTES < MAX_WIRE_BYTES <= AGENT_BLOB_BYTES + 2**20
    for mode, listen in (("client", False), ("router", True)):
        cfg = zenoh_config(mode, ["tcp/127.0.0.1:7447"], listen=listen)
        assert int(cfg.get_json("transport/link/rx/max_message_size")) == MAX_WIRE_BYTES


def test_a_long_query_gives_up_when_its_replier_goes_and_collects_when_it_answers(pair) -> None:
    """collect_while: a replier that dies mid-work fails the call at once, not after the query's timeout; one
    that answers is collected as by collect."""
    import threading
    import time

    server, client = pair
    slow, release = server.keys.bench_echo(7), threading.Event()
    server.serve(slow, lambda q: (release.wait(10), encode(Ack(ok=True)))[1])
    ready(server, client)
    there = threading.Event()
    there.set()
    start = time.monotonic()
    threading.Timer(0.3, there.clear).start()  # its liveliness token goes while it works
    with pytest.raises(RemoteError, match="liveliness token went"):
        client.collect_while(slow, client.start_request(slow, None, timeout=30), Ack, there.is_set)
    assert time.monotonic() - start < 5  # not the query's 30 s
    release.set()
    there.set()
    replies = client.start_request(slow, None, timeout=30)
    assert client.collect_while(slow, replies, Ack, there.is_set) == [Ack(ok=True)]


def test_credentials_come_from_the_environment_and_a_password_file(monkeypatch, tmp_path) -> None:
    from services.common import Credentials, zenoh_config

    monkeypatch.delenv("TWINLOOP_ZENOH_USER", raising=False)
    assert Credentials.from_env() is None  # a router without authentication
    monkeypatch.setenv("TWINLOOP_ZENOH_USER", "twin")
    monkeypatch.delenv("TWINLOOP_ZENOH_PASSWORD", raising=False)
    monkeypatch.delenv("TWINLOOP_ZENOH_PASSWORD_FILE", raising=False)
    with pytest.raises(SystemExit, match="TWINLOOP_ZENOH_USER=twin needs"):
        Credentials.from_env()
    (tmp_path / "pw").write_text("from-the-secret\n")
    monkeypatch.setenv("TWINLOOP_ZENOH_PASSWORD_FILE", str(tmp_path / "pw"))
    creds = Credentials.from_env()
    assert creds == Credentials("twin", "from-the-secret")
    cfg = zenoh_config("client", ["tcp/127.0.0.1:7447"], credentials=creds)
    assert cfg.get_json("transport/auth/usrpwd/user") == '"twin"'
