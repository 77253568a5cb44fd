"""services.common over a real embedded Zenoh router, in one process: typed replies and their failures."""

from __future__ import annotations

import pytest

from proto import ProtoError, encode
from proto.messages import Ack
from services.common import BadReply, Rejected, RemoteError, Service, open_router
from twinloop.experiment import free_port


@pytest.fixture()
def pair():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    server, client = Service("server", endpoint, "unit"), Service("client", endpoint, "unit")
    yield server, client
    client.close()
    server.close()
    router.close()


def ready(server: Service, client: Service) -> None:
    """Declarations travel in order: once the client sees the token declared after the queryables, the router
    knows the queryables too (the services announce themselves the same way)."""
    server.token(server.keys.alive("unit", "server"))
    client.wait_alive(client.keys.alive_all("unit"), 1, timeout=10)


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


def test_a_host_waiting_for_its_join_time_counts_a_malformed_clock_and_waits_on(pair) -> None:
    """vehicle_agent --join-at: a bad pt/clock sample is counted, not taken for the time; the right time is."""
    import threading

    from proto.messages import Clock
    from services.vehicle_agent.service import wait_for_clock

    pt, host = pair
    ready(host, pt)
    done = threading.Event()
    waiter = threading.Thread(target=lambda: (wait_for_clock(host, 8.0), done.set()), daemon=True)
    waiter.start()
    pub = pt.publisher(pt.keys.pt_clock)
    clock = lambda t: encode(Clock(tick=int(t * 2), t=t, phase=0, vehicles=1, hosts=1))  # noqa: E731
    for _ in range(50):  # until the subscriber is declared and sees samples
        pub.put(b"\x93garbage")
        pub.put(clock(7.5))
        if host.rejects.counts:
            break
        done.wait(0.1)
    assert dict(host.rejects.counts).get(host.keys.pt_clock, 0) >= 1
    assert not done.is_set()  # 7.5 s and garbage are not 8 s
    pub.put(clock(8.0))
    assert done.wait(5)
