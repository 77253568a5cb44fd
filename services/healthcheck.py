"""The containers' health check: `python -m services.healthcheck` exits 0 while the service's ready file
($TWINLOOP_READY_FILE) was refreshed within $TWINLOOP_HEALTHY_WITHIN_S seconds (default 30), 1 otherwise.

A service writes the file once it serves and refreshes it while it makes progress (`Service.ready`, `beat`): a
process that is up but stuck (a handler that never returns, a tick loop that hangs) turns unhealthy.
"""

from __future__ import annotations

import os
import sys
import time

DEFAULT_WITHIN_S = 30.0


def check(path: str | None, within_s: float, now: float | None = None) -> tuple[bool, str]:
    """(healthy, why) for the ready file at `path`."""
    if not path:
        return False, "TWINLOOP_READY_FILE is not set"
    try:
        age = (time.time() if now is None else now) - os.path.getmtime(path)
    except OSError:
        return False, f"not serving yet ({path} is missing)"
    if age > within_s:
        return False, f"stuck: no progress for {age:.0f} s (more than {within_s:g} s)"
    return True, f"progress {age:.1f} s ago"


def main() -> int:
    ok, why = check(os.environ.get("TWINLOOP_READY_FILE"),
                    float(os.environ.get("TWINLOOP_HEALTHY_WITHIN_S", DEFAULT_WITHIN_S)))
    print(why)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
