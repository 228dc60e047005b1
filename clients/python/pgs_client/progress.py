"""A one-line text progress bar for `train`, on stderr: no dependency, redrawn at most 5 times a second."""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from typing import TextIO

WIDTH = 30
REDRAW_SECONDS = 0.2
MEAN_OF = 10


class Progress:
    """`episodes 37/200 [#####.........] return 45.0, mean of 10 38.2, 1,234 steps/s`."""

    def __init__(self, total: int, out: TextIO | None = None) -> None:
        self.total = total
        self.out = out if out is not None else sys.stderr
        self.start = self.last = time.monotonic()
        self.steps = 0

    def update(self, returns: Sequence[float], steps: int) -> None:
        self.steps = steps
        now = time.monotonic()
        if now - self.last >= REDRAW_SECONDS or len(returns) >= self.total:
            self.last = now
            print("\r" + self.line(returns, now), end="", file=self.out, flush=True)

    def line(self, returns: Sequence[float], now: float) -> str:
        done = len(returns)
        filled = WIDTH * done // self.total if self.total else WIDTH
        rate = self.steps / max(now - self.start, 1e-9)
        text = f"episodes {done}/{self.total} [{'#' * filled}{'.' * (WIDTH - filled)}]"
        if returns:
            recent = returns[-MEAN_OF:]
            text += f" return {returns[-1]:.1f}, mean of {len(recent)} {sum(recent) / len(recent):.1f}"
        return text + f", {rate:,.0f} steps/s"

    def close(self) -> None:
        print(file=self.out, flush=True)
