"""The experiment's progress display: a bar on a terminal, lines that a log can show where stderr is a file."""

from __future__ import annotations

import io

from tqdm import tqdm

from twinloop.progress import LogLines, progress_display


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_file_gets_a_line_each_time_a_run_passes_another_twentieth_and_one_at_its_end() -> None:
    out = io.StringIO()
    display = progress_display(3500, "online/s1", 0, file=out)
    assert isinstance(display, LogLines)
    for t in range(0, 3501, 25):  # the engine reports every few simulated seconds
        display.update(t - display.n)
    display.update(0)  # the executor reports the end once more
    lines = out.getvalue().splitlines()
    assert [line.split()[1] for line in lines] == [f"{p}%" for p in range(0, 101, 5)]
    assert lines[7].startswith("online/s1  35% (1225/3500 sim-s) after ")
    assert "\r" not in out.getvalue()


def test_a_jump_past_several_steps_prints_one_line() -> None:
    out = io.StringIO()
    display = LogLines(100, "dt-k1/s2", out)
    display.update(0)
    display.update(62)
    display.update(38)
    assert [line.split()[1] for line in out.getvalue().splitlines()] == ["0%", "62%", "100%"]


def test_a_terminal_gets_a_tqdm_bar() -> None:
    display = progress_display(10, "online/s1", 0, file=Terminal())
    assert isinstance(display, tqdm)
    display.close()


def test_the_default_is_stderr_as_it_is_when_a_run_starts(monkeypatch) -> None:
    """Not as it was at import: pytest's capfd, a redirected stderr, a Ray driver's stream."""
    out = io.StringIO()
    monkeypatch.setattr("sys.stderr", out)
    progress_display(10, "online/s1", 0).update(10)
    assert out.getvalue().startswith("online/s1 100% (10/10 sim-s)")
