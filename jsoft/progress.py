"""Progress of long work, on a terminal and in a log file alike.

    bar = progress_bar(total=len(jobs), desc="fit", unit="frame")   # tqdm on a terminal, else LogLines
    bar.update(n); bar.set_postfix(loss="0.12"); bar.close()

tqdm's carriage returns pile up in one line of a log file and wait in its buffer for a newline, so when
stderr is not a terminal the bar is replaced by `LogLines`: one whole line every `every` seconds (and at
the end), which is what a user tailing a log of a 30-minute stage wants to see.
"""
from __future__ import annotations

import sys
import time


class LogLines:
    """The progress bar's interface for a log file: one whole line on stderr every `every` seconds."""

    def __init__(self, total: int | None, initial: int = 0, desc: str = "", unit: str = "step", every: float = 30.0):
        self.total, self.n, self.desc, self.unit, self.every = total, initial, desc, unit, every
        self.t0 = self.last = time.perf_counter()
        self.start, self.postfix = initial, ""

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.perf_counter()
        if now - self.last >= self.every or self.n == self.total:
            self.last = now
            rate = (self.n - self.start) / max(now - self.t0, 1e-9)
            of = f"/{self.total}" if self.total else ""
            print(f"{self.desc}: {self.unit} {self.n}{of}, {rate:.2f} {self.unit}s/s, {now - self.t0:.0f} s{self.postfix}",
                  file=sys.stderr, flush=True)

    def set_postfix(self, refresh: bool = False, **kw) -> None:
        self.postfix = "".join(f", {k} {v}" for k, v in kw.items())

    def close(self) -> None:
        pass


def progress_bar(total: int | None, desc: str, *, unit: str = "step", initial: int = 0, show: bool = True):
    """A tqdm bar when stderr is a terminal (or nothing is shown), else `LogLines` every 30 s."""
    if sys.stderr.isatty() or not show:
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=not show, dynamic_ncols=True,
                    leave=False)
    return LogLines(total, initial, desc, unit)
