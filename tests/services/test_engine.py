"""`--engine services`: the progress display follows the PT's clock from the orchestrator's REST status.
(Its results equal the in-process engine's task by task: tests/services/test_stack.py.)"""

from __future__ import annotations

import urllib.error

import pytest

from services import engine


class FakeStack:
    """A stack whose REST status first does not answer, then gives the clock."""

    def __init__(self, answers: list) -> None:
        self.answers, self.asked = answers, 0

    def rest(self, path: str, timeout_s: float) -> dict:
        assert path == "/api/v1/status"
        self.asked += 1
        answer = self.answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer


def test_the_clock_reporter_passes_the_pts_time_on_at_most_once_a_second(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [100.0]
    monkeypatch.setattr(engine.time, "monotonic", lambda: now[0])
    stack = FakeStack([urllib.error.URLError("refused"), {"detail": "the PT does not answer"},
                       {"clock": {"t": 12.5}}, {"clock": {"t": 20.0}}])
    seen: list[float] = []
    step = engine._clock_reporter(stack, seen.append)
    for _ in range(3):  # not up, then an error body, then the clock: each a second apart
        step()
        step()  # within the same second: not asked
        now[0] += 1.0
    assert seen == [12.5] and stack.asked == 3
    step()
    assert seen == [12.5, 20.0]
