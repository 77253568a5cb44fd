"""The experiment's progress display, one per run: a tqdm bar on a terminal, plain lines in a log.

A redrawn bar written to a file is one line that never ends (carriage returns), so `make run > log` showed
`0/3500` for its whole length; where stderr is not a terminal each run prints one line whenever it passes
another `LINE_EVERY` of its total, and one when it ends.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from tqdm import tqdm

LINE_EVERY = 0.05  # of a run's simulated length


class LogLines:
    """tqdm's `n` / `update` / `close`, as lines for a log: "online/s1  35% (1225/3500 sim-s) after 130 s"."""

    def __init__(self, total: int, desc: str, file: TextIO) -> None:
        self.total, self.desc, self.file = total, desc, file
        self.n = 0
        self._step = max(1, round(total * LINE_EVERY))
        self._next = 0  # the first update prints: the run has started
        self._start = time.monotonic()

    def update(self, by: int) -> None:
        self.n += by
        if self.n < self._next:
            return
        done = self.n / self.total if self.total else 1.0
        print(f"{self.desc} {100 * done:3.0f}% ({self.n}/{self.total} sim-s) after "
              f"{time.monotonic() - self._start:.0f} s", file=self.file, flush=True)
        ended = self.n >= self.total
        self._next = self.total + 1 if ended else min(self.total, (self.n // self._step + 1) * self._step)

    def close(self) -> None:
        pass


Display = tqdm | LogLines


def progress_display(total: int, desc: str, position: int, file: TextIO | None = None) -> Display:
    """A run's display on `file` (default: sys.stderr as it is when called, not when this module was imported)."""
    file = sys.stderr if file is None else file
    if file.isatty():
        return tqdm(total=total, desc=desc, unit="sim-s", position=position, leave=True, dynamic_ncols=True,
                    file=file)
    return LogLines(total, desc, file)
