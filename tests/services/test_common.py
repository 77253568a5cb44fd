"""services.common over a real embedded Zenoh router, in one process: typed replies and their failures."""

from __future__ import annotations

import pytest
from helpers import ready

from proto import ProtoError, encode
from proto.messages import Ack
from services.common import BadReply, Rejected, RemoteError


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
