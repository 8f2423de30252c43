"""Where the time of one registration goes: milliseconds per stage (``RegistrationResult.timings_ms``).

The registration opens a stage around each part of its work (``with timer.stage("pose"): ...``);
the algorithm itself neither reads a clock nor subtracts one time from another.
"""
from __future__ import annotations

import time
from contextlib import contextmanager


class StageTimer:
    """Milliseconds per named stage of one run, counted from the timer's construction.

    Time goes to the innermost open stage: a pose fit opened inside the hypothesis search is pose
    time, not classification time. A stage opened again adds to its total. A stage enters ``ms``
    (its total so far, nested openings included) when it closes at the top level (no other stage
    open) without raising: a run cut short by a refusal lists only the stages it finished, and the
    fits nested in the search count as pose once the pose stage itself finishes. ``total()`` adds
    the whole run's time; time outside every stage counts in the total only. ``clock``: seconds,
    monotonic.
    """

    def __init__(self, clock=time.perf_counter):
        self._clock = clock
        self._start = self._mark = clock()
        self._open: list[str] = []
        self._spent: dict[str, float] = {}
        self.ms: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str):
        self._charge()
        self._open.append(name)
        try:
            yield
        finally:
            self._charge()
            self._open.pop()
        if not self._open:   # reached only when the stage's work did not raise
            self.ms[name] = self._spent[name]

    def total(self) -> dict[str, float]:
        """``ms`` with the whole run so far as ``total``."""
        self.ms["total"] = (self._clock() - self._start) * 1e3
        return self.ms

    def _charge(self) -> None:
        now = self._clock()
        if self._open:
            self._spent[self._open[-1]] = self._spent.get(self._open[-1], 0.0) + (now - self._mark) * 1e3
        self._mark = now
