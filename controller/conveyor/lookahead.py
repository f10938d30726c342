"""How far ahead of the bus a tracked pick's setpoints are queued (rows of one bus period).

Rows queued are rows the live correction can no longer move: the fewer, the closer the TCP follows
the part. Rows not queued in time run the drives' queue dry, and a drive that stops getting
setpoints mid-move latches a following error. ``Lookahead`` keeps ``base`` rows queued while the
streaming loop runs on time and, once a loaded machine has stalled it, twice the longest recent
stall (forgotten with a half-life), up to ``most``: a buffer that rides through the next stall.
"""
from __future__ import annotations

import time

#: rows kept queued while the loop runs on time (2 ms each: 80 ms), and the most after stalls
BASE_ROWS = 40
MOST_ROWS = 125
#: how fast a stall is forgotten (s)
HALF_LIFE_S = 2.0


class Lookahead:
    """``turn()`` at each turn of the streaming loop: the rows to keep queued now."""

    def __init__(self, period_s: float, base: int = BASE_ROWS, most: int = MOST_ROWS,
                 half_life_s: float = HALF_LIFE_S) -> None:
        self.period_s = period_s
        self.base, self.most, self.half_life_s = base, most, half_life_s
        self._gap_rows = 0.0  # the longest gap between two turns lately, in rows (decaying)
        self._last: float | None = None

    def turn(self, now: float | None = None, resting: bool = False) -> int:
        """Rows to keep queued. ``resting``: the axes stood still with nothing queued since the last
        turn (a wait for the next target, not a stall)."""
        now = time.monotonic() if now is None else now
        if self._last is not None:
            dt = now - self._last
            self._gap_rows *= 0.5 ** (dt / self.half_life_s)
            if not resting:
                self._gap_rows = max(self._gap_rows, dt / self.period_s)
        self._last = now
        return self.rows()

    def rows(self) -> int:
        return int(min(self.most, max(self.base, 2.0 * self._gap_rows)))
