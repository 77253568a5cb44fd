"""Helpers shared by the stack and container tests: REST calls and bounded waits."""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.request


def http(port: int, path: str, body: dict | None = None) -> tuple[int, dict]:
    """(status, JSON body) of a GET (or a POST with `body`) on 127.0.0.1:port; (0, {}) when nothing answers."""
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", method="POST" if body is not None else "GET",
                                 data=json.dumps(body).encode() if body is not None else None,
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=15) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())
    except (urllib.error.URLError, ConnectionError, TimeoutError, OSError):
        return 0, {}


def wait_for(pred, timeout: float, what: str, step: float = 0.2):
    """pred()'s first truthy value within `timeout` seconds, else an AssertionError naming `what`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        out = pred()
        if out:
            return out
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def status(port: int) -> dict:
    """The orchestrator's /api/v1/status, or {} while it (or the PT behind it) does not answer."""
    code, body = http(port, "/api/v1/status")
    return body if code == 200 else {}
